"""User-facing errors.

An :class:`InputError` is bad input the user can fix (a missing folder, a corrupt image, a
malformed calibration file).  Its message is one line that names the file and says what to do;
the CLI prints it as ``error: <message>`` and exits with code 2, without a traceback.
A :class:`TrackingError` is input that was read but could not be tracked: fewer than half of
its frames could be placed (exit code 3); nothing is written.
"""


class InputError(Exception):
    """Bad user input: one-line message naming the file and the fix (CLI exit code 2)."""


class TrackingError(Exception):
    """Tracking placed under half of the frames: one line saying what was seen and what to try
    (CLI exit code 3)."""
