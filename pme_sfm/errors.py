"""The one exception type for bad user input, so the CLI can print it without a traceback."""


class InputError(ValueError):
    """A user-supplied file or option is missing or malformed. The message names the file."""
