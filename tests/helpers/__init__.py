"""Test-only helpers shared by several test files (imported as ``helpers.*``: pytest puts tests/ on the path)."""
