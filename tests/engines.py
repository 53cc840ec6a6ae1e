"""Skip marks for the tests that need an optional engine (PyBullet, Safety-Gymnasium)."""

import pytest

from envs import safety_gym

try:
    import pybullet  # noqa: F401

    HAVE_BULLET = True
except ImportError:
    HAVE_BULLET = False

needs_bullet = pytest.mark.skipif(
    not HAVE_BULLET, reason="pybullet is not installed (pip install -e '.[bullet]')"
)
needs_safety_gym = pytest.mark.skipif(
    not safety_gym.is_available(), reason=f"Safety-Gymnasium is not installed; {safety_gym.INSTALL_HINT}"
)
