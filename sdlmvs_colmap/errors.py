"""User-facing errors: the CLI prints their message as one line and exits non-zero."""


class SdlmvsError(Exception):
    """An error caused by the user's input or environment, with a message that says what to do."""

    exit_code = 2
