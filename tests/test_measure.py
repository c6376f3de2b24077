"""tuning.measure's file: the rows with the arguments and versions that made them."""
from __future__ import annotations

import json

import tuning.measure as tm
from hydrojax import io


def test_out_file_keeps_rows_arguments_and_versions(tmp_path, monkeypatch, capsys):
    row = {"horizon_s": 0.5, "steps": 5000, "batch": 4, "mode": "reverse", "checkpoint": False, "block": 100,
           "compile_s": 20.0, "gradient_s": 2.5, "forward_s": 0.5, "ratio": 5.0, "xla_gradient_bytes": 1.5e7,
           "peak_rss_bytes": 1_800_000_000}
    seen = {}

    def fake(horizons, batches, modes, checkpoint, block, repeats, log=None):
        seen.update(horizons=horizons, batches=batches, checkpoint=checkpoint)
        if log:
            log(tm.format_table([row], header=False))
        return [row]

    monkeypatch.setattr(tm, "measure", fake)
    out = tmp_path / "bench.json"
    assert tm.main(["--horizons", "0.5", "--batches", "4", "--no-checkpoint", "--out", str(out)]) == 0
    assert seen == {"horizons": [0.5], "batches": [4], "checkpoint": False}
    data = json.loads(out.read_text())
    assert data["rows"] == [row]
    assert data["command"] == ["python", "-m", "tuning.measure", "--horizons", "0.5", "--batches", "4",
                               "--no-checkpoint", "--out", str(out)]
    assert data["arguments"]["no_checkpoint"] is True and data["arguments"]["horizons"] == [0.5]
    assert data["versions"] == io.versions() and data["versions"]["jax"]
    table = capsys.readouterr().out
    assert "| 0.5 | 5000 | 4 | reverse (no ckpt) | 100 | 20 | 2.5 | 0.5 | 5 | 15.0 | 1800 |" in table
