"""The progress bar every long call shows (simulate, sweep, tune)."""
from __future__ import annotations

__all__ = ["progress_bar"]


def progress_bar(**kwargs):
    """A tqdm bar: the notebook widget where ipywidgets is installed, the text bar otherwise.

    ``tqdm.auto`` alone warns "IProgress not found" in a notebook without ipywidgets
    (not a dependency of hydrojax); the text bar works there as in a terminal.
    """
    from importlib.util import find_spec

    if find_spec("ipywidgets") is not None:
        from tqdm.auto import tqdm
    else:
        from tqdm import tqdm
    return tqdm(**kwargs)
