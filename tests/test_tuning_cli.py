"""`hydrojax tune` (tuning.cli): the options reach the tuning config and tune(); a bad
value exits 2 with one line naming the key, before anything is drawn or compiled."""
from __future__ import annotations

import argparse

import jax
import pytest

from tuning import cli as tcli
from tuning import run as tr
from tuning.config import DEFAULTS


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


def _exit_2(argv, capsys):
    with pytest.raises(SystemExit) as info:
        tcli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("hydrojax tune: error: ") and err.count("\n") == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize("seed", ["4294967000", "99999999999", "2147483647", "-1"])
def test_a_seed_whose_streams_leave_31_bits_exits_2(fake_tune, capsys, tmp_path, seed):
    """--seed 4294967000 crashed with an OverflowError (its validation stream, seed + 100003, in
    uint32); 2147483647 was accepted though its streams exceed the [0, 2^31) of every other seed."""
    from tuning.config import SEED_LIMIT, SEED_SPAN
    err = _exit_2(["--seed", seed, "--out", str(tmp_path / "o")], capsys)
    assert f"[tuning] seed = {seed}: expected a whole number in [0, {SEED_LIMIT})" in err
    assert not fake_tune and not (tmp_path / "o").exists()
    assert tcli.main(["--seed", str(SEED_LIMIT - 1), "--out", str(tmp_path / "p")]) == 0
    assert fake_tune[-1]["tcfg"]["tuning"]["seed"] == SEED_LIMIT - 1
    # --help states the same range
    tune_parser = tcli.add_tune_parser(argparse.ArgumentParser(prog="hydrojax").add_subparsers())
    assert f"2^31 - {SEED_SPAN}" in " ".join(tune_parser.format_help().split())


def _write(tmp_path, text):
    p = tmp_path / "t.toml"
    p.write_text(text)
    return str(p)


def _tiny(duration=0.2, startup=0.1, val_duration=0, eval_duration=0, extra=""):
    """A tuning file of a run with no iterations (nothing but reference runs and the held-out sweep)."""
    return (f"[tuning]\nduration = {duration}\nstartup = {startup}\nbatch = 2\niterations = 0\nkeys = [\"k1\"]\n"
            f"[validation]\nn = 2\nduration = {val_duration}\n"
            f"[evaluation]\nn = 2\nduration = {eval_duration}\nchunk = 2\ndtype = \"training\"\n"
            f"[baseline]\nmethods = []\nchunk = 2\n{extra}")


@pytest.mark.parametrize("sec", ["evaluation", "validation"])
def test_a_horizon_that_is_no_whole_number_of_steps_exits_2_before_anything_runs(capsys, tmp_path, monkeypatch, sec):
    """The real tune (not faked): [evaluation] / [validation] duration 0.20005 at dt 1e-4 was
    refused only after training (or the reference runs), naming [sim] duration, with a
    half-written --out; now the one line names the key, and nothing is drawn or written."""
    from tuning import run as tr

    def no_draw(*a, **k):
        raise AssertionError("drew realizations before refusing the horizon")

    monkeypatch.setattr(tr, "draw", no_draw)
    path = _write(tmp_path, _tiny(**{"eval_duration" if sec == "evaluation" else "val_duration": 0.20005}))
    err = _exit_2(["--tuning", path, "-q", "--out", str(tmp_path / "o")], capsys)
    assert (f"[{sec}] duration = 0.20005 s is not a whole number of steps of [sim] dt = 0.0001 s (2000.5 steps)"
            in err) and "[sim] duration" not in err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("objective, needle", [
    ("joint_weights = [inf, 1.0]", "[objective] joint_weights = [inf, 1.0]: expected a list of finite numbers >= 0"),
    ("ref_scale = inf", "[objective] ref_scale = inf: expected \"auto\" or a finite number > 0"),
])
def test_infinite_objective_numbers_exit_2(fake_tune, capsys, tmp_path, objective, needle):
    """joint_weights = [inf, 1] ran to the end with every update dropped (the loss NaN)."""
    path = _write(tmp_path, _tiny(extra=f"[objective]\n{objective}\n"))
    assert needle in _exit_2(["--tuning", path, "--out", str(tmp_path / "o")], capsys)
    assert not fake_tune and not (tmp_path / "o").exists()


def test_report_files_lists_what_this_run_wrote(tmp_path):
    for f in tr.RESULT_FILES:
        (tmp_path / f).write_text("")
    (tmp_path / tr.CHECKPOINT_NAME).unlink()
    listed = tr.report_files(tmp_path, measured=False, heldout=False)
    assert listed == [f for f in tr.RESULT_FILES if f not in (tr.CHECKPOINT_NAME, tr.COST_NAME, "heldout.npz",
                                                               "cdf_rms_e1_late.png")]
    assert tr.report_files(tmp_path, measured=True, heldout=True) == [f for f in tr.RESULT_FILES
                                                                      if f != tr.CHECKPOINT_NAME]


@pytest.mark.slow  # ~45 s; report_files itself is tested above
def test_the_report_lists_only_the_files_the_run_left(capsys, tmp_path):
    """A real (tiny) run with [baseline] cost_ratio fixed and no iterations: no cost.json and no
    checkpoint are written, and report.md's Files section must not list them; the log says
    that nothing is trained."""
    path = _write(tmp_path, _tiny(duration=0.02, startup=0.01, extra="cost_ratio = 3.0\n"))
    out = tmp_path / "o"
    assert tcli.main(["--tuning", path, "-q", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert ("[tuning] iterations = 0: no training; the result is the Table 2 gains, validated and evaluated "
            "as they are") in " ".join(err.split())
    text = (out / "report.md").read_text()
    files = text.split("## Files\n\n", 1)[1].strip().split(", ")
    on_disk = sorted(p.name for p in out.iterdir() if p.name != "report.md")
    assert sorted(files) == on_disk
    assert tr.COST_NAME not in files and tr.CHECKPOINT_NAME not in files and "heldout.npz" in files


def test_quick_is_the_preset_and_the_command_line_is_recorded(fake_tune, tmp_path):
    """--quick alone is the quick preset (tuning/configs/quick.toml), and tune() gets the command
    line that the files' headers and report.md record."""
    from tuning.config import load_tuning
    assert tcli.main(["--quick", "-q", "--out", str(tmp_path / "o")]) == 0
    got = fake_tune[-1]
    assert got["tcfg"].to_dict() == load_tuning(preset="quick").to_dict() != load_tuning().to_dict()
    assert got["command"] == tr.command_line() and got["command"].startswith("hydrojax")


@pytest.mark.parametrize("start", ["Table 2", "starting gains"])
def test_the_heldout_means_are_logged_per_gain_set(monkeypatch, tmp_path, capsys, start):
    """The closing log line: the starting gains' and the tuned gains' held-out means, each
    under its name (summary.json's start_gains: Table 2 or not)."""
    st = {start: {"rms_e1_late": {"mean": [1.0, 2.0]}}, "tuned (gradient)": {"rms_e1_late": {"mean": [3.0, 4.0]}}}
    monkeypatch.setattr(tr, "tune", lambda *a, **k: {"heldout": st, "start_gains": start})
    assert tcli.main(["-q", "--out", str(tmp_path / "o")]) == 0
    err = capsys.readouterr().err
    assert f"held-out mean rms_e1_late per joint: {start} 1.000e+00, 2.000e+00; tuned 3.000e+00, 4.000e+00" in err
    assert err.endswith(f"hydrojax tune: report: {tmp_path / 'o' / 'report.md'}\n")


def test_an_interrupted_tune_exits_130(monkeypatch, tmp_path, capsys):
    """Ctrl-C in `python -m tuning.cli` (as in hydrojax.cli): exit 130 and one line, no traceback."""
    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(tr, "tune", interrupted)
    with pytest.raises(SystemExit) as info:
        tcli.main(["-q", "--out", str(tmp_path / "o")])
    assert info.value.code == 130 and "hydrojax tune: interrupted" in capsys.readouterr().err


def test_a_reader_of_stdout_that_left_exits_tune_with_141(monkeypatch, tmp_path, capsys):
    """As in hydrojax.cli: `python -m tuning.cli ... | head -1` ends with 141 and says nothing,
    whether the reader left while tune wrote or by the final flush of stdout."""
    def reader_left(*a, **k):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(tr, "tune", reader_left)
    with pytest.raises(SystemExit) as info:
        tcli.main(["-q", "--out", str(tmp_path / "o")])
    assert info.value.code == 141 and capsys.readouterr().err == ""

    # or a reader gone by the final flush of stdout, after tune has finished
    class Gone:
        def write(self, s):
            return len(s)

        def flush(self):
            raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(tr, "tune", lambda *a, **k: {"heldout": {}})
    monkeypatch.setattr("sys.stdout", Gone())
    with pytest.raises(SystemExit) as info:
        tcli.main(["-q", "--out", str(tmp_path / "p")])
    assert info.value.code == 141


def test_devices_reaches_the_host_setup_before_jax_starts(fake_tune, monkeypatch, tmp_path):
    """--devices N is the host device count tune's batches are split over (the regenerate line
    of a run passes the count it ran with); left out, one per core."""
    from hydrojax import host
    seen = []
    monkeypatch.setattr(host, "configure_host", lambda devices=None, **kw: seen.append(devices) or {})
    assert tcli.main(["--devices", "3", "-q", "--out", str(tmp_path / "o")]) == 0
    assert tcli.main(["-q", "--out", str(tmp_path / "p")]) == 0
    assert seen == [3, None]


def test_resume_without_a_checkpoint_says_it_starts_from_the_beginning(fake_tune, tmp_path, capsys):
    """--resume into a folder with no checkpoint.npz is a fresh start, and the log says so;
    with a checkpoint there, nothing is said (training logs where it resumes)."""
    out = tmp_path / "o"
    assert tcli.main(["--resume", "-q", "--out", str(out)]) == 0
    assert f"hydrojax tune: --resume: no checkpoint in {out}; starting from the beginning" in capsys.readouterr().err
    out.mkdir()
    (out / "checkpoint.npz").write_text("kept")
    assert tcli.main(["--resume", "-q", "--out", str(out)]) == 0
    assert "no checkpoint" not in capsys.readouterr().err
    assert [c["resume"] for c in fake_tune] == [True, True]


def test_c3_is_a_controller_and_the_help_gives_each_options_default(fake_tune, tmp_path):
    assert tcli.main(["--controller", "C3", "-q", "--out", str(tmp_path / "o")]) == 0
    assert fake_tune[-1]["tcfg"]["tuning"]["controller"] == "C3"
    parser = tcli.add_tune_parser(argparse.ArgumentParser(prog="hydrojax").add_subparsers())
    text = " ".join(parser.format_help().split())
    d = DEFAULTS["tuning"]
    for key, shown in (("iterations", f"{d['iterations']};"), ("batch", f"{d['batch']})"),
                       ("duration", f"{d['duration']:g})"), ("controller", f"{d['controller']})")):
        assert f"([tuning] {key}; default {shown}" in text, key
    assert d["iterations"] != d["batch"]  # else the check above could not tell them apart


def test_tune_runs_in_float64(fake_tune, monkeypatch, tmp_path):
    """tune's numbers are float64: x64 on before anything is drawn."""
    updates = []
    real_update = jax.config.update
    monkeypatch.setattr(jax.config, "update", lambda k, v: (updates.append((k, v)), real_update(k, v))[1])
    assert tcli.main(["-q", "--out", str(tmp_path / "o")]) == 0
    assert ("jax_enable_x64", True) in updates


def test_zero_options_override_the_tuning_file(fake_tune, tmp_path):
    """--seed 0 and --iterations 0 are values, not 'unset': they override the --tuning file's."""
    path = _write(tmp_path, "[tuning]\nseed = 5\niterations = 7\n")
    assert tcli.main(["--tuning", path, "--seed", "0", "--iterations", "0", "-q", "--out", str(tmp_path / "o")]) == 0
    t = fake_tune[-1]["tcfg"]["tuning"]
    assert (t["seed"], t["iterations"]) == (0, 0)
    assert tcli.main(["--tuning", path, "-q", "--out", str(tmp_path / "p")]) == 0
    assert (fake_tune[-1]["tcfg"]["tuning"]["seed"], fake_tune[-1]["tcfg"]["tuning"]["iterations"]) == (5, 7)
