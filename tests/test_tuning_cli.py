"""`hydrojax tune` (tuning.cli): the options reach the tuning config and tune(); a bad
value exits 2 with one line naming the key, before anything is drawn or compiled."""
from __future__ import annotations

import pytest

from tuning import cli as tcli
from tuning import run as tr


@pytest.fixture
def fake_tune(monkeypatch):
    seen = []

    def fake(cfg, tcfg, out, **kw):
        seen.append(dict(cfg=cfg, tcfg=tcfg, out=out, **kw))
        return {"heldout": {}}

    monkeypatch.setattr(tr, "tune", fake)
    return seen


def test_tune_options_reach_the_tuning_config_and_tune(fake_tune, tmp_path):
    conf = tmp_path / "c.toml"
    conf.write_text("[scenario]\nsigma_q = 1e-4\n")
    assert tcli.main(["--quick", "--config", str(conf), "--iterations", "3", "--batch", "2", "--duration", "2.0",
                      "--seed", "9", "--controller", "C2", "--resume", "-q", "--out", str(tmp_path / "o")]) == 0
    got = fake_tune[-1]
    t = got["tcfg"]["tuning"]
    assert (t["iterations"], t["batch"], t["duration"], t["seed"], t["controller"]) == (3, 2, 2.0, 9, "C2")
    assert got["resume"] is True and got["progress"] is False and str(got["out"]) == str(tmp_path / "o")
    assert float(got["cfg"].scenario["sigma_q"][0]) == 1e-4
    assert tcli.main(["--out", str(tmp_path / "p")]) == 0
    got = fake_tune[-1]
    assert got["resume"] is False and got["progress"] is True
    from tuning.config import load_tuning
    assert got["tcfg"].to_dict() == load_tuning().to_dict()


@pytest.mark.parametrize("argv, needle", [(["--batch", "0"], r"[tuning] batch = 0: expected a whole number >= 1"),
                                          (["--duration", "-1"], "[tuning] duration = -1.0: must be > 0")])
def test_a_bad_tuning_value_exits_2_naming_the_key(fake_tune, capsys, tmp_path, argv, needle):
    with pytest.raises(SystemExit) as info:
        tcli.main([*argv, "--out", str(tmp_path / "o")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("hydrojax tune: error: ") and needle in err and err.count("\n") == 1
    assert not fake_tune and not (tmp_path / "o").exists()
