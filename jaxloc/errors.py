"""The one user-facing error type: a one-line message that names the file and the fix."""


class JaxlocError(Exception):
    """Bad input or a failed stage, reported to the user as one line (no traceback).

    CLIs catch it in :func:`jaxloc.cli.main_guard` and print ``error: <message>``; with
    ``--debug`` the traceback is shown too.
    """
