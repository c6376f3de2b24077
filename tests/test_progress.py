"""The progress bar: the text bar where ipywidgets is missing (tqdm.auto would warn in a notebook)."""
import importlib.util
import io

from hydrojax import progress


def test_the_text_bar_without_ipywidgets_and_the_auto_bar_with_it(monkeypatch):
    import tqdm
    import tqdm.auto
    real = importlib.util.find_spec
    for present, cls in ((False, tqdm.std.tqdm), (True, tqdm.auto.tqdm)):
        monkeypatch.setattr(importlib.util, "find_spec",
                            lambda name, *a, present=present: (real("tqdm") if present else None)
                            if name == "ipywidgets" else real(name, *a))
        bar = progress.progress_bar(total=3, initial=1, desc="sweep", unit="block", file=io.StringIO(), mininterval=0)
        assert type(bar) is cls, present
        # every option reaches the bar (a resumed sweep or tune starts at its initial count)
        assert (bar.total, bar.n, bar.desc, bar.unit) == (3, 1, "sweep", "block")
        bar.close()
