"""User-facing errors: one line that names the problem and the fix."""

import sys


class SuiteError(Exception):
    """An error caused by the user's input. The CLI prints it as one line and exits 2."""


class ConfigError(SuiteError):
    """A bad configuration key or value."""


class UnknownIdError(SuiteError):
    """An id (task, algorithm, variant, env) that is not registered."""


class InvalidActionError(SuiteError, ValueError):
    """An algorithm produced an action the environment cannot take (NaN, inf, wrong shape)."""


def user_errors() -> tuple[type[Exception], ...]:
    """The exception types that are the user's to fix, for ``except user_errors():``.

    The CLI prints them as one line and exits 2; the executors hand them back
    as they are, not as a failed job with a traceback. They are SuiteError and
    the envs' ``envs.errors.EnvError``: the envs depend on no framework, so
    their errors cannot derive from SuiteError. EnvError is looked up, not
    imported: an env error exists only once ``envs.errors`` is loaded, and
    importing the envs (Gymnasium, the env ids) would slow every command.
    """
    env_errors = sys.modules.get("envs.errors")
    return (SuiteError,) if env_errors is None else (SuiteError, env_errors.EnvError)
