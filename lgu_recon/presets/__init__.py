"""Pipeline presets: ``--pipeline NAME`` reads ``NAME.yaml`` of this package."""
