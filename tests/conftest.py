"""Test defaults as in diffrax: float64 and strict dtype promotion.

float32 behaviour is tested explicitly (tests that build float32 Params)."""
import atexit
import os
import shutil
import tempfile
from pathlib import Path

# Several JAX processes share one GPU in a test run (two xdist workers, the notebooks'
# kernels, which inherit this environment): by default each would preallocate 75 % of
# its memory and the second would run out. Set before JAX starts; a user's value wins.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

# One XLA compilation cache for the whole run. XLA's compiles are about half of the suite's
# time (1070 of 2080 worker-seconds, 2026-12-25), and some programs come back: a test that
# runs `tune` three times, the CLI's processes and the notebooks' kernels compiling what a
# worker compiled before. Those are read back, not compiled again. The directory is
# made by the first process that loads this file (pytest itself, or xdist's controller) and
# inherited by every process started after it; it is removed when that process exits, so a
# run never reads a cache another run wrote. A user's own JAX_COMPILATION_CACHE_DIR wins.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _xla_cache = tempfile.mkdtemp(prefix="hydrojax-tests-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _xla_cache
    atexit.register(shutil.rmtree, _xla_cache, ignore_errors=True)
    # the closed loops take seconds to compile; the many small jits are not worth a file
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

import jax  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

# pyproject's addopts run the suite on two pytest-xdist workers, one test file per worker
# at a time (``--dist loadfile``: a file's module fixtures, most of them compiled closed
# loops, are built once). PYTEST_XDIST_WORKER is set in a worker, unset in a plain run (``-n 0``).
_IN_XDIST_WORKER = "PYTEST_XDIST_WORKER" in os.environ


def _module_of(item):
    return getattr(item, "module", None)


# The costliest test files, costliest first (worker seconds in a clean-clone CI run on the
# evening of 2026-12-25: the closed loop ~320, the Monte Carlo engine ~190, the tuning run
# ~185, ..., the distributions ~13). xdist hands out whole files in collection order
# (pyproject's ``--no-loadscope-reorder``; by default it would order them by their number
# of tests, which put the notebooks' ~140 s last), so the long files start first and the
# short ones fill in at the end, where they even out the two workers. A file not named
# here keeps its place after them.
_COSTLIEST_FIRST = ("test_closed_loop.py", "test_montecarlo.py", "test_tuning_run.py", "test_optimize.py",
                    "test_cli.py", "test_simulation.py", "test_baselines.py", "test_golden.py",
                    "test_evaluate.py", "test_sweep_plots.py", "test_realizations.py", "test_distributions.py")
_renamed = [n for n in _COSTLIEST_FIRST if not (Path(__file__).parent / n).is_file()]
assert not _renamed, f"tests/conftest.py orders files that are not there: {_renamed}"


def _run_order(item):
    name = item.path.name
    starts_work = hasattr(_module_of(item), "start_beside_tests")
    return (not starts_work, _COSTLIEST_FIRST.index(name) if name in _COSTLIEST_FIRST else len(_COSTLIEST_FIRST))


def pytest_collection_modifyitems(session, config, items):
    """Under xdist, the files whose tests start work beside the others (``start_beside_tests``:
    the notebooks' kernels) go first, so that the worker given them starts that work at
    once rather than last; then the costliest files (above). Every worker collects and
    reorders alike (xdist checks that); the order within a file is kept (a stable sort)."""
    if _IN_XDIST_WORKER:
        items.sort(key=_run_order)


def pytest_collection_finish(session):
    """In a plain run, once the selection is known, start what a test module runs beside
    the others (``start_beside_tests(items)``: the notebooks' kernels, tests/test_notebooks.py).
    Under xdist every worker collects every test but runs only some, so nothing is started
    here: the module's own fixture starts it in the worker that runs it (first, above)."""
    if session.config.option.collectonly or _IN_XDIST_WORKER:
        return
    modules = {id(m): m for m in (_module_of(i) for i in session.items) if m is not None}
    for mod in modules.values():
        start = getattr(mod, "start_beside_tests", None)
        if start is not None:
            start([i for i in session.items if _module_of(i) is mod])


class _RecordingBar:
    """A stand-in for ``hydrojax.progress.progress_bar`` that records what a run tells its bar."""

    def __init__(self, total, initial=0, **kw):
        self.total, self.initial, self.n, self.closed, self.desc = total, initial, initial, False, kw.get("desc")
        self.updates, self.posts, self.post_strs = [], [], []

    def update(self, k):
        self.updates.append(k)
        self.n += k

    def set_postfix_str(self, s="", refresh=True):
        self.post_strs.append(s)

    def set_postfix(self, post, refresh=True):
        self.posts.append(dict(post))

    def close(self):
        self.closed = True


@pytest.fixture
def fake_bars(monkeypatch):
    """Every progress bar a test's run opens, as a list of recording bars (none drawn)."""
    from hydrojax import progress
    bars = []
    monkeypatch.setattr(progress, "progress_bar", lambda *a, **kw: bars.append(_RecordingBar(*a, **kw)) or bars[-1])
    return bars
