"""Session set-up shared by every test file.

The tests that spawn ``python -m lgu_recon.cli`` (batch jobs, hang and kill checks) must run the
checkout under test.  A child's ``sys.path`` starts from its own working directory, so without
this it imports whichever ``lgu_recon`` the interpreter's environment has installed: another
checkout's, when a virtual environment is shared between clones.
"""

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def pytest_configure(config):
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
