"""The one exception type whose message is shown to users as a one-line error."""


class MocppError(Exception):
    """Bad input or an impossible request; the message is a complete one-line explanation."""
