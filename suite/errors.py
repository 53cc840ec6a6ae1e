"""User-facing errors: one line that names the problem and the fix."""


class SuiteError(Exception):
    """An error caused by the user's input. The CLI prints it as one line and exits 2."""


class ConfigError(SuiteError):
    """A bad configuration key or value."""


class UnknownIdError(SuiteError):
    """An id (task, algorithm, variant, env) that is not registered."""


class InvalidActionError(SuiteError, ValueError):
    """An algorithm produced an action the environment cannot take (NaN, inf, wrong shape)."""
