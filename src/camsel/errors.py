"""The one error type every shell turns into a one-line message and exit code 2."""


class InputError(ValueError):
    """Bad user input (argument, file, matrix); the message is one line."""
