"""Loaded before any test module: the suite's pinned numerics (suite.numerics) must be set
before NumPy and torch load, as in every process the suite trains in."""

import suite  # noqa: F401  (pins the numerics)
