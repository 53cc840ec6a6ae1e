"""The suite's framework: registry, runner, results store, executors, CLI."""

from suite import numerics

# First, before anything imports NumPy or torch: their kernels are chosen as they load.
numerics.pin()


def _drop_unrelated_import_notice() -> None:
    """gymnasium-robotics (installed for Safety-Gymnasium) is loaded as a gymnasium plugin
    by every `import gymnasium` and prints a notice about its Adroit hand envs, which the
    suite never uses, into every process's stderr. The notice lives in a dict that is
    read at import time; emptying that entry before gymnasium is imported silences it
    without touching installed files."""
    try:
        from farama_notifications import notifications
    except ImportError:
        return
    notifications.pop("gymnasium_robotics", None)


_drop_unrelated_import_notice()
