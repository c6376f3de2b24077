"""Test defaults as in diffrax: float64 and strict dtype promotion.

float32 behaviour is tested explicitly (tests that build float32 Params)."""
import os
import tempfile

# One persistent compilation cache for the whole run, shared by the xdist workers and the
# subprocesses some tests start (they inherit the environment: set here, in the
# controlling process, before jax is imported and before any worker starts; the
# notebooks' kernels each get a sub-folder, see test_notebooks.py). Many tests build the
# same closed loop through different entry points, and XLA:CPU compiles are most of the
# suite's time; the cache compiles each once per run (test_cli.py + test_closed_loop.py in
# one process: 338 s -> 301 s). It lives in a fresh temporary folder, removed at the end,
# so a run never reuses another run's executables. A user's own JAX_COMPILATION_CACHE_DIR
# is respected; HYDROJAX_TEST_NO_CACHE=1 turns the cache off.
if ("PYTEST_XDIST_WORKER" not in os.environ and "JAX_COMPILATION_CACHE_DIR" not in os.environ
        and os.environ.get("HYDROJAX_TEST_NO_CACHE") != "1"):
    _COMPILE_CACHE = tempfile.TemporaryDirectory(prefix="hydrojax-test-xla-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = os.environ["HYDROJAX_TEST_XLA_CACHE"] = _COMPILE_CACHE.name

import jax  # noqa: E402 -- after the cache folder is in the environment

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")

# pyproject's addopts run the suite on two pytest-xdist workers, one test file per worker
# at a time (``--dist loadfile``: a file's module fixtures, most of them compiled closed
# loops, are built once). PYTEST_XDIST_WORKER is set in a worker, unset in a plain run (``-n 0``).
_IN_XDIST_WORKER = "PYTEST_XDIST_WORKER" in os.environ


def _module_of(item):
    return getattr(item, "module", None)


def pytest_collection_modifyitems(session, config, items):
    """Under xdist, the files whose tests start work beside the others (``start_beside_tests``:
    the notebooks' kernels) go first, so that the worker given them starts that work at
    once rather than last. Every worker collects and reorders alike (xdist checks that)."""
    if _IN_XDIST_WORKER:
        items.sort(key=lambda i: not hasattr(_module_of(i), "start_beside_tests"))  # stable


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
