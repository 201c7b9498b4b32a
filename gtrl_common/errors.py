"""The one exception type for bad user input, and the validation one-liner that raises it.

The CLI prints a GTRLError's message as one `error:` line and exits 2 — never a traceback.
Messages say what to do; library messages describe values and fields, not CLI flags.
"""


class GTRLError(ValueError):
    """Bad input from a user (config value, file, path): the message says what to do."""


def check(condition: bool, message: str) -> None:
    """Raise GTRLError(message) unless condition holds: validation one-liner."""
    if not condition:
        raise GTRLError(message)
