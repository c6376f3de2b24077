"""Test defaults as in diffrax: float64 and strict dtype promotion.

float32 behaviour is tested explicitly (tests that build float32 Params)."""
import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_numpy_dtype_promotion", "strict")


def pytest_collection_finish(session):
    """Once the selection is known, start what a test module runs beside the others
    (``start_beside_tests(items)``: the notebooks' kernels, tests/test_notebooks.py)."""
    if session.config.option.collectonly:
        return
    modules = {id(m): m for m in (getattr(i, "module", None) for i in session.items) if m is not None}
    for mod in modules.values():
        start = getattr(mod, "start_beside_tests", None)
        if start is not None:
            start([i for i in session.items if getattr(i, "module", None) is mod])
