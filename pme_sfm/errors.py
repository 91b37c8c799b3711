"""The one exception type for bad user input, so the CLI can print it without a traceback."""


class InputError(ValueError):
    """A user-supplied file or option is missing or malformed. The message names the file."""


class StageError(RuntimeError):
    """A stage could not produce its output from valid input (e.g. no camera registered).
    The message says what failed and why; the CLI exits with 1 and no traceback."""


class ReconstructionError(StageError):
    """No camera pair could be reconstructed; the message says which cameras failed and why."""
