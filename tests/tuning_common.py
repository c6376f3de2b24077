"""What several tuning test files share: a short horizon that starts on the command,
and comparisons of whole runs (bitwise pytrees, summaries without their timings)."""
from __future__ import annotations

import jax
import numpy as np

T = 0.05  # [s] 500 steps
# The paper's start (q2 0.3 rad off the command) saturates the valve for ~0.5 s,
# where the error cannot depend on the gains; starting on the command keeps
# every gain in play in 0.05 s.
Q0_ON_COMMAND = {"scenario": {"q0": [1.05, 0.5]}}


class Crash(Exception):
    """Raised by a test to kill a run at a chosen point."""


def without_timings(obj):
    """A summary, history or history.csv without its wall-clock entries (keys with "seconds")."""
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if "seconds" not in k}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


def same(a, b):
    """Two pytrees of the same structure with bitwise equal leaves."""
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
