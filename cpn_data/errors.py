"""Errors for a user's mistakes: the CLI prints them as one line, never a traceback."""


class CpnError(Exception):
    """A problem with the user's input (a file, an option, a config value)."""


class ConfigError(CpnError):
    """A bad configuration key or value."""


class InputError(CpnError):
    """A bad input file: unreadable, empty, non-finite, wrong units, corrupt."""
