"""The base of every error a user can cause (a wrong path, a bad file, a mismatched configuration, missing
weights): the CLI prints its message as one line and exits non-zero, without a traceback. Anything else is a bug
and keeps its traceback."""


class UserError(Exception):
    """A problem with the user's input, files, configuration or environment; the message says what to do."""


class ConfigError(UserError, ValueError):
    """A configuration value out of its range or of the wrong kind."""
