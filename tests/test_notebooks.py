"""Every notebook in notebooks/ runs top to bottom, at a small size, and is committed clean.

Convention for notebook authors (one for all notebooks, so this test needs no
per-notebook code):

* The first code cell holds the notebook's size parameters (DURATION, number
  of realizations, iterations, ...) with their full-size defaults, and then
  reads the environment variable ``HYDROJAX_NB_SMALL``: when it is set
  (to "1"), the cell shrinks every parameter to a smoke-test size that
  runs in well under a minute on 2 CPU cores (e.g. ``DURATION = 0.1``).
  A notebook may also honour its own finer overrides (notebook 01 reads
  ``HYDROJAX_NB_DURATION``).
* The notebook writes its files relative to its working directory (this test
  runs it in a temporary folder) and enables float64 itself.
* It shows at least one figure as an ``image/png`` output (``IPython.display.Image``
  of a saved PNG, or an inline matplotlib figure).
* It is committed without outputs or execution counts.
"""
from __future__ import annotations

import asyncio
import base64
import os
import tempfile
import threading
from pathlib import Path

import nbclient
import nbformat
import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parent.parent / "notebooks").glob("*.ipynb"))
TIMEOUT_PER_CELL = 600  # [s] a compile on a loaded 2-core machine can take a minute or two


def _ids(paths):
    return [p.stem for p in paths]


def test_the_three_notebooks_are_there():
    """The parametrized tests below would pass with no notebook at all."""
    assert [p.name for p in NOTEBOOKS] == ["01_paper_reproduction.ipynb", "02_monte_carlo.ipynb",
                                           "03_gain_tuning.ipynb"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_is_committed_without_outputs(path):
    nb = nbformat.read(path, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "a notebook without code"
    for i, c in enumerate(code):
        assert c.outputs == [] and c.execution_count is None, f"code cell {i} has outputs: clear them"
    assert "HYDROJAX_NB_SMALL" in code[0].source, "the first code cell must read HYDROJAX_NB_SMALL"


# The notebooks' run, started by conftest.py as soon as the selection holds a notebook run
# test: their kernels (separate processes, mostly tracing and compiling) then run beside
# the rest of the suite, on the core time a single test process leaves idle, instead of
# after it (~140 s of a ~1150 s CI run when they ran on their own).
_BESIDE: dict = {}


def _execute_all(folder: Path) -> dict:
    """Every notebook executed at its small size, all at once (one kernel each), in
    ``folder``/<name>: path -> the executed notebook, or the exception its run raised."""
    env = dict(os.environ, HYDROJAX_NB_SMALL="1", MPLBACKEND="Agg")

    async def run(path):
        nb = nbformat.read(path, as_version=4)
        where = folder / path.stem
        where.mkdir(parents=True, exist_ok=True)
        client = nbclient.NotebookClient(nb, timeout=TIMEOUT_PER_CELL, kernel_name="python3",
                                         resources={"metadata": {"path": str(where)}})
        await client.async_execute(env=env)  # raises CellExecutionError with the failing cell's traceback
        return nb

    async def run_all():
        return await asyncio.gather(*(run(p) for p in NOTEBOOKS), return_exceptions=True)

    return dict(zip(NOTEBOOKS, asyncio.run(run_all())))


def start_beside_tests(items) -> None:
    """conftest.py's hook, once the selection is known: if it runs a notebook, start them all now."""
    if any(getattr(i, "originalname", "") == "test_notebook_runs_at_small_size" for i in items):
        _start()


def _start() -> None:
    """Execute the notebooks in a thread (their kernels are processes of their own; the
    thread only waits), once."""
    if _BESIDE:
        return
    tmp = tempfile.TemporaryDirectory(prefix="hydrojax-notebooks-")
    box: dict = {}

    def work():
        try:
            box["results"] = _execute_all(Path(tmp.name))
        except BaseException as exc:  # noqa: BLE001 -- reported by the tests that wait for it
            box["error"] = exc

    thread = threading.Thread(target=work, name="notebooks", daemon=True)
    _BESIDE.update(thread=thread, box=box, tmp=tmp)
    thread.start()


@pytest.fixture(scope="module")
def executed():
    """path -> the executed notebook (or its exception): the run started beside the tests,
    waited for here, or (this module imported some other way) run now."""
    _start()
    _BESIDE["thread"].join()
    box = _BESIDE["box"]
    yield box.get("results") or {p: box.get("error") for p in NOTEBOOKS}
    _BESIDE["tmp"].cleanup()


@pytest.mark.parametrize("path", NOTEBOOKS, ids=_ids(NOTEBOOKS))
def test_notebook_runs_at_small_size(path, executed):
    nb = executed[path]
    if isinstance(nb, BaseException):
        raise nb
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    errors = [o for o in outputs if o.output_type == "error"]
    assert not errors, errors[0].get("evalue") if errors else ""
    # a newcomer reads every warning as something wrong (tqdm's "IProgress not found"
    # without ipywidgets, its "clamping frac" when a bar's fractions overshoot, ...)
    warned = [line for o in outputs if o.output_type == "stream" and o.name == "stderr"
              for line in o.text.splitlines() if "Warning" in line]
    assert not warned, warned[:3]
    images = [o for o in outputs if o.output_type in ("display_data", "execute_result")
              and "image/png" in o.get("data", {})]
    assert images, "the notebook showed no figure"
    for o in images:
        png = base64.b64decode(o["data"]["image/png"])
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000, "an empty or broken figure"
