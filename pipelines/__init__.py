"""Pipeline presets (``--pipeline NAME`` reads ``NAME.yaml``); installed as ``lgu_recon.presets``."""
