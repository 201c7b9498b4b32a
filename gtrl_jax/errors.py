"""The one exception type for bad user input: the CLI prints its message and exits 2."""


class GTRLError(ValueError):
    """Bad input from a user (config value, file, path): the message says what to do."""
