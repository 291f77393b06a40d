"""User-facing errors.

An :class:`InputError` is bad input the user can fix (a missing folder, a corrupt image, a
malformed calibration file).  Its message is one line that names the file and says what to do;
the CLI prints it as ``error: <message>`` and exits with code 2, without a traceback.
"""


class InputError(Exception):
    """Bad user input: one-line message naming the file and the fix (CLI exit code 2)."""
