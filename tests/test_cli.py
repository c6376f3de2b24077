"""The command line (hydrojax.cli): files, array names and shapes, numbers that agree
with each other, bitwise repeats from a written config.toml, and one-line errors
with exit status 2 for every bad input, before anything is compiled.

``main([...])`` runs in-process (one compile per distinct static SimConfig, which
the tests share); durations are 0.02 s = 200 steps of dt = 1e-4.
"""
from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import types

import numpy as np
import pytest

import hydrojax as hj
from hydrojax import cli, io

DT = 1e-4
DURATION = 0.02
N = int(round(DURATION / DT))
ARRAYS = ("t", "q", "qdot", "Pa", "Pb", "q_d", "e1", "tau", "usat", "zhat2", "zhat3", "zhate2", "zhate3",
          "F2hat", "F3hat", "Fdchat", "lumped2", "lumped3")
METRIC_KEYS = ("rms_e1", "rms_e1_late", "max_abs_e1_after_2s", "sat_fraction", "max_abs_tau", "finite",
               "p_min", "p_max")
PER_JOINT = ("rms_e1", "rms_e1_late", "max_abs_e1_after_2s", "sat_fraction", "max_abs_tau")


def _simulate(out, *extra):
    return cli.main(["simulate", "--duration", str(DURATION), "--out", str(out), "-q", *extra])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """C1, noise on, seed 3, every step recorded."""
    out = tmp_path_factory.mktemp("cli") / "c1"
    assert _simulate(out, "--controller", "C1", "--seed", "3", "--noise") == 0
    return out


def _json(path):
    return json.loads(path.read_text())


def test_simulate_writes_the_named_arrays_in_time_joint_layout(run_dir):
    assert sorted(p.name for p in run_dir.iterdir()) == ["config.toml", "metrics.json", "trajectory.npz"]
    tr = io.load_npz(run_dir / "trajectory.npz")
    assert set(tr) == set(ARRAYS) == set(hj.RECORD_FIELDS)
    assert tr["t"].shape == (N + 1,)
    for name in ARRAYS[1:]:
        assert tr[name].shape == (N + 1, 2), name
        assert tr[name].dtype == np.float64, name
        assert np.all(np.isfinite(tr[name])), name
    np.testing.assert_allclose(tr["t"], np.arange(N + 1) * DT, rtol=0, atol=1e-15)
    # e1 is the true error q - q_d; q_d is the command of MODEL.md 1.7 at t_k
    assert np.array_equal(tr["e1"], tr["q"] - tr["q_d"])
    t = tr["t"]
    q1d = 0.42 * np.sin(1.25 * t) * (1 - np.exp(-0.5 * t)) + 1.05
    q2d = 0.22 * np.cos(2.2 * t) * (1 - np.exp(-0.5 * t)) + 0.5
    np.testing.assert_allclose(tr["q_d"], np.stack([q1d, q2d], 1), rtol=0, atol=1e-14)
    np.testing.assert_allclose(tr["q"][0], [np.pi / 3, 0.2], rtol=0, atol=1e-15)
    # usat is tau clipped to the valve's +-10 V
    assert np.array_equal(tr["usat"], np.clip(tr["tau"], -10.0, 10.0))
    assert np.all((tr["Pa"] >= 0) & (tr["Pa"] <= 5e6) & (tr["Pb"] >= 0) & (tr["Pb"] <= 5e6))


def test_simulate_metrics_agree_with_the_trajectory(run_dir):
    """Recorded at every step, the trajectory must reproduce the per-step metrics."""
    m = _json(run_dir / "metrics.json")
    assert set(METRIC_KEYS) <= set(m)
    assert m["controller"] == "C1" and m["seed"] == 3
    for key in PER_JOINT:
        assert len(m[key]) == 2, key
    tr = io.load_npz(run_dir / "trajectory.npz")
    e1, tau, usat = tr["e1"], tr["tau"][:-1], tr["usat"][:-1]  # inputs applied at steps 0 .. N-1
    np.testing.assert_allclose(m["rms_e1"], np.sqrt(np.mean(e1 ** 2, axis=0)), rtol=1e-12)
    k_late = (N + 1) // 2
    np.testing.assert_allclose(m["rms_e1_late"], np.sqrt(np.mean(e1[k_late:] ** 2, axis=0)), rtol=1e-12)
    # shorter than 2 s: the window "t >= 2 s" is the final state alone
    np.testing.assert_allclose(m["max_abs_e1_after_2s"], np.abs(e1[-1]), rtol=1e-12)
    np.testing.assert_allclose(m["sat_fraction"], np.mean(usat != tau, axis=0), rtol=0, atol=0)
    np.testing.assert_allclose(m["max_abs_tau"], np.max(np.abs(tau), axis=0), rtol=1e-15)
    p = np.concatenate([tr["Pa"], tr["Pb"]], axis=1)
    assert m["p_min"] == pytest.approx(p.min(), rel=1e-15) and m["p_max"] == pytest.approx(p.max(), rel=1e-15)
    assert m["finite"] is True and m["fail_reason"] == "ok" and m["fail_time"] is None


def test_written_config_resolves_every_value_and_the_run(run_dir):
    cfg = hj.load_config(run_dir / "config.toml")
    assert cfg.sim["controller"] == "C1" and cfg.sim["seed"] == 3 and cfg.sim["noise"] is True
    assert cfg.sim["duration"] == DURATION and cfg.sim["dt"] == DT and cfg.sim["record_every"] == 1
    # every other value is MODEL.md's default, which the command line did not change
    expect = hj.default_config().with_sim(controller="C1", seed=3, noise=True, duration=DURATION, record_every=1)
    assert cfg.to_dict() == expect.to_dict()
    assert "version" in (run_dir / "config.toml").read_text()


def test_repeat_from_written_config_is_bitwise_identical(run_dir, tmp_path):
    again = tmp_path / "again"
    assert cli.main(["simulate", "--config", str(run_dir / "config.toml"), "--out", str(again), "-q"]) == 0
    a, b = io.load_npz(run_dir / "trajectory.npz"), io.load_npz(again / "trajectory.npz")
    assert set(a) == set(b)
    for name in a:
        assert np.array_equal(a[name], b[name]), name
    assert _json(run_dir / "metrics.json") == _json(again / "metrics.json")
    assert (run_dir / "config.toml").read_text() == (again / "config.toml").read_text()
    # an option given on the command line overrides the file: another seed, another noise draw
    other = tmp_path / "seed4"
    assert cli.main(["simulate", "--config", str(run_dir / "config.toml"), "--seed", "4", "--out", str(other),
                     "-q"]) == 0
    c = io.load_npz(other / "trajectory.npz")
    assert not np.array_equal(a["tau"], c["tau"])
    assert hj.load_config(other / "config.toml").sim["seed"] == 4


def test_record_every_decimates_the_trajectory_not_the_metrics(run_dir, tmp_path):
    k = 5
    out = tmp_path / "dec"
    assert _simulate(out, "--controller", "C1", "--seed", "3", "--record-every", str(k)) == 0
    dec, full = io.load_npz(out / "trajectory.npz"), io.load_npz(run_dir / "trajectory.npz")
    assert dec["t"].shape == (N // k + 1,) and dec["q"].shape == (N // k + 1, 2)
    np.testing.assert_allclose(dec["t"], np.arange(N // k + 1) * k * DT, rtol=0, atol=1e-15)
    for name in ARRAYS:
        np.testing.assert_allclose(dec[name], full[name][::k], rtol=1e-12, atol=1e-12 * np.max(np.abs(full[name])),
                                   err_msg=name)
    md, mf = _json(out / "metrics.json"), _json(run_dir / "metrics.json")
    for key in PER_JOINT:
        np.testing.assert_allclose(md[key], mf[key], rtol=1e-12, err_msg=key)


def test_simulate_prints_the_metrics_table(run_dir, tmp_path, capsys):
    assert _simulate(tmp_path / "p", "--controller", "C1", "--seed", "5") == 0
    out = capsys.readouterr().out
    m = _json(tmp_path / "p" / "metrics.json")
    assert "| metric | link | C1 |" in out
    assert f"{m['rms_e1'][0]:.3e}" in out and f"{m['rms_e1'][1]:.3e}" in out
    assert str(tmp_path / "p" / "trajectory.npz") in out


def test_cli_options_map_onto_sim_keys(tmp_path):
    """Unspecified options come from the config file, given ones override it."""
    f = tmp_path / "c.toml"
    f.write_text("[sim]\ncontroller = 'C3'\nduration = 0.5\nseed = 9\nnoise = false\n[gains]\nk1 = [90, 400]\n")
    parser = cli.build_parser()
    cfg = cli.config_from_args(parser.parse_args(["simulate", "--config", str(f), "--out", "x"]))
    assert (cfg.sim["controller"], cfg.sim["duration"], cfg.sim["seed"], cfg.sim["noise"]) == ("C3", 0.5, 9, False)
    assert cfg.gains["k1"].tolist() == [90.0, 400.0]
    args = parser.parse_args(["simulate", "--config", str(f), "--out", "x", "--controller", "C2", "--duration",
                              "0.1", "--dt", "5e-5", "--seed", "2", "--noise", "--record-every", "7",
                              "--dtype", "float32"])
    cfg = cli.config_from_args(args)
    assert cfg.sim == {**cfg.sim, "controller": "C2", "duration": 0.1, "dt": 5e-5, "seed": 2, "noise": True,
                       "record_every": 7, "dtype": "float32"}
    assert cfg.params("C2").plant.beta.dtype == np.float32
    assert cli.config_from_args(parser.parse_args(["simulate", "--out", "x", "--no-noise"])).sim["noise"] is False
    # compare prefers record_every = 100, unless the file or the command line sets it
    assert cli.config_from_args(parser.parse_args(["compare"]), {"record_every": 100}).sim["record_every"] == 100
    g = tmp_path / "g.toml"
    g.write_text("[sim]\nrecord_every = 20\n")
    args = parser.parse_args(["compare", "--config", str(g)])
    assert cli.config_from_args(args, {"record_every": 100}).sim["record_every"] == 20
    args = parser.parse_args(["compare", "--config", str(g), "--record-every", "4"])
    assert cli.config_from_args(args, {"record_every": 100}).sim["record_every"] == 4


def test_compare_writes_metrics_by_controller_table_and_figures(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert cli.main(["compare", "--duration", str(DURATION), "--out", str(out), "-q"]) == 0
    printed = capsys.readouterr().out
    m = _json(out / "metrics.json")
    assert list(m) == ["C1", "C2", "C3"]
    for c in m:
        assert set(METRIC_KEYS) <= set(m[c]), c
        assert m[c]["finite"] is True
    # the three controllers really differ (C2 and C3 drop terms and change k3)
    assert len({m[c]["max_abs_tau"][0] for c in m}) == 3
    md = (out / "metrics.md").read_text()
    assert "| metric | link | C1 | C2 | C3 |" in md and "| metric | link | C1 | C2 | C3 |" in printed
    assert f"{m['C2']['rms_e1_late'][1]:.3e}" in md
    assert "not checked" in md  # 0.02 s is far too short for the paper's claim about t >= 2 s
    for c in m:
        tr = io.load_npz(out / c / "trajectory.npz")
        assert tr["t"].shape == (N // 100 + 1,)  # compare's default record_every = 100
        assert _json(out / c / "metrics.json") == {"controller": c, "seed": 0, **m[c]}
        assert hj.load_config(out / c / "config.toml").sim["controller"] == c
    assert hj.load_config(out / "config.toml").sim["record_every"] == 100
    pngs = sorted(p.name for p in out.glob("*.png"))
    assert pngs == sorted(f"{s}.png" for s in hj.plots.FIGURES) and len(pngs) == 9
    for name in pngs:
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n", name
        width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
        assert width >= 800 and height >= 500, name
    # the runs read back (hj.load_result) draw the same figures, byte for byte
    redrawn = hj.plots.paper_figures({c: hj.load_result(out / c) for c in m}, tmp_path / "redrawn")
    assert [p.name for p in redrawn] == [f"{s}.png" for s in hj.plots.FIGURES]
    for p in redrawn:
        assert p.read_bytes() == (out / p.name).read_bytes(), p.name
    # the written config.toml repeats the whole comparison; into a folder holding an earlier
    # comparison's files that this one does not write (a figure, a controller's run), which go
    again = tmp_path / "again"
    for f in ("fig11_earlier.png", "C4/metrics.json", "C4/config.toml"):
        (again / f).parent.mkdir(parents=True, exist_ok=True)
        (again / f).write_text("an earlier comparison's")
    (again / "notes.txt").write_text("mine")
    assert cli.main(["compare", "--config", str(out / "config.toml"), "--out", str(again), "-q"]) == 0
    assert _json(again / "metrics.json") == m
    for c in m:
        a, b = io.load_npz(out / c / "trajectory.npz"), io.load_npz(again / c / "trajectory.npz")
        assert all(np.array_equal(a[k], b[k]) for k in a), c
    assert sorted(p.relative_to(again).as_posix() for p in again.rglob("*") if p.is_file()) == sorted(
        p.relative_to(out).as_posix() for p in out.rglob("*") if p.is_file()) + ["notes.txt"]


def test_a_command_may_write_again_into_its_own_results_folder(tmp_path, monkeypatch, capsys):
    """The default --out results/compare holds an earlier comparison: compare runs again
    there (simulate into it is refused), as simulate does in a simulate folder."""
    class Reached(Exception):
        pass

    def reached(*a, **k):
        raise Reached

    monkeypatch.setattr(hj, "compare", reached)
    monkeypatch.setattr(hj, "simulate", reached)
    (tmp_path / "cmp").mkdir()
    (tmp_path / "cmp" / "metrics.md").write_text("an earlier comparison")
    (tmp_path / "sim").mkdir()
    (tmp_path / "sim" / "trajectory.npz").write_text("an earlier run")
    for command, out in (("compare", "cmp"), ("simulate", "sim")):
        with pytest.raises(Reached):
            cli.main([command, "--out", str(tmp_path / out), "-q"])
    with pytest.raises(SystemExit) as info:
        cli.main(["simulate", "--out", str(tmp_path / "cmp"), "-q"])
    assert info.value.code == 2 and "hydrojax compare" in capsys.readouterr().err


def test_metrics_table_shows_each_links_value_and_both_pressure_bounds():
    m = {"rms_e1": [1e-3, 2e-3], "rms_e1_late": [3e-4, 4e-4], "max_abs_e1_after_2s": [5e-4, 6e-4],
         "sat_fraction": [0.25, 0.5], "max_abs_tau": [12.0, 34.0], "finite": True, "p_min": 1.5e5, "p_max": 4.25e6}
    table = cli.format_metrics_table({"C1": m})
    assert "| RMS e1, whole run [rad] | 1 | 1.000e-03 |" in table and "|  | 2 | 2.000e-03 |" in table
    assert "| max abs tau [V] | 1 | 12 |" in table and "|  | 2 | 34 |" in table
    assert "| min chamber pressure [MPa] | | 0.1500 |" in table
    assert "| max chamber pressure [MPa] | | 4.2500 |" in table


def test_paper_claim_check():
    good = {c: {"rms_e1_late": [v, v], "max_abs_e1_after_2s": [2 * v, 2 * v], "finite": True,
                "p_min": 0.0, "p_max": 5e6} for c, v in (("C1", 1.0), ("C2", 2.0), ("C3", 3.0))}
    assert cli.paper_claim(good, 0.0, 5e6) == (True, [])
    bad = json.loads(json.dumps(good))
    bad["C2"]["max_abs_e1_after_2s"][1] = 1.0
    bad["C3"]["p_max"] = 5.1e6
    holds, why = cli.paper_claim(bad, 0.0, 5e6)
    assert not holds and len(why) == 2
    assert "max_abs_e1_after_2s link 2: C1" in why[0] and "C3 pressures" in why[1]
    # the order is C1 < C2 < C3 whatever order the metrics come in
    shuffled = {c: good[c] for c in ("C3", "C1", "C2")}
    assert cli.paper_claim(shuffled, 0.0, 5e6) == (True, [])


# --- bad input: exit status 2, one line naming the key, nothing written -------------------

BAD_TOML = [
    ("unknown section", "[plantt]\nbeta = 1.0e9\n", "[plantt]"),
    ("unknown key", "[gains]\nk9 = 1.0\n", "k9"),
    ("unknown sim key", "[sim]\nduratoin = 1.0\n", "duratoin"),
    ("wrong number of per-joint values", "[gains]\nk1 = [80, 500, 3]\n", "k1"),
    ("per-joint values in plant", "[plant]\nAa = [1e-3]\n", "Aa"),
    ("zero gain", "[gains]\nk2 = [0, 500]\n", "k2"),
    ("negative controller gain", "[C2]\nk3 = -350\n", "k3"),
    ("negative leakage", "[gains]\ng_W2 = -0.1\n", "g_W2"),
    ("zero dt", "[sim]\ndt = 0.0\n", "dt"),
    ("negative duration", "[sim]\nduration = -1.0\n", "duration"),
    ("not a whole number of steps", "[sim]\nduration = 0.00015\n", "duration"),
    ("dt too large for the gains", "[sim]\ndt = 1e-3\nduration = 0.01\n", "dt"),
    ("zero record_every", "[sim]\nrecord_every = 0\n", "record_every"),
    ("unknown controller", "[sim]\ncontroller = 'C4'\n", "controller"),
    ("not TOML", "[sim\nduration = 1\n", "not valid TOML"),
    ("boolean gain", "[gains]\nk1 = true\n", "k1"),
    ("boolean in a per-joint list", "[plant]\nBv = [30.0, false]\n", "Bv"),
    ("negative seed", "[sim]\nseed = -1\n", "seed"),
    ("seed beyond 31 bits", "[sim]\nseed = 2147483648\n", "seed"),
]

BAD_FLAGS = [
    ("zero dt", ["--dt", "0"], "dt"),
    ("negative dt", ["--dt=-1e-4"], "dt"),
    # a separate negative value in exponent form reaches the range check ('[sim] dt = -0.0001:
    # must be a finite number > 0'), not argparse's 'expected one argument'
    ("negative dt as its own word", ["--dt", "-1e-4"], "[sim] dt = -0.0001: must be a finite number > 0"),
    ("negative dt, signed exponent", ["--dt", "-1e+4"], "[sim] dt = -10000.0: must be a finite number > 0"),
    ("infinite dt", ["--dt", "inf"], "[sim] dt = inf: must be a finite number > 0"),
    ("negative duration as its own word", ["--duration", "-2E0"], "[sim] duration = -2.0: must be a finite number > 0"),
    ("not-a-number duration", ["--duration", "nan"], "[sim] duration = nan: must be a finite number > 0"),
    ("zero duration", ["--duration", "0"], "duration"),
    ("negative duration", ["--duration=-0.01"], "duration"),
    ("not a whole number of steps", ["--duration", "0.00015"], "duration"),
    ("dt too large for the gains", ["--dt", "1e-3", "--duration", "0.01"], "wc1"),
    ("zero record_every", ["--record-every", "0"], "record_every"),
    ("missing config file", ["--config", "/nonexistent/x.toml"], "/nonexistent/x.toml"),
]


def _expect_exit_2(capsys, argv, needle, out):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err.strip()
    assert needle in err
    assert "\n" not in err and "Traceback" not in err
    assert not out.exists()  # rejected before anything ran or was written


@pytest.mark.parametrize("what, text, needle", BAD_TOML, ids=[b[0] for b in BAD_TOML])
def test_bad_config_file_exits_2_naming_the_key(tmp_path, capsys, what, text, needle):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    out = tmp_path / "out"
    _expect_exit_2(capsys, ["simulate", "--config", str(f), "--out", str(out), "-q"], needle, out)


@pytest.mark.parametrize("what, flags, needle", BAD_FLAGS, ids=[b[0] for b in BAD_FLAGS])
def test_bad_option_exits_2_naming_the_key(tmp_path, capsys, what, flags, needle):
    out = tmp_path / "out"
    _expect_exit_2(capsys, ["simulate", "--controller", "C1", "--out", str(out), "-q", *flags], needle, out)
    _expect_exit_2(capsys, ["compare", "--out", str(out), "-q", *flags], needle, out)


def test_out_that_cannot_be_a_folder_exits_2_before_running(tmp_path, capsys, monkeypatch):
    """A file where the output folder should be is refused naming --out, before any simulation
    (a 20 s run must not be lost at the end for it)."""
    afile = tmp_path / "afile"
    afile.write_text("x")

    def ran(*a, **k):
        raise AssertionError("the run started before --out was checked")

    monkeypatch.setattr(hj, "simulate", ran)
    monkeypatch.setattr(hj, "compare", ran)
    for out in (afile, afile / "sub"):
        for argv in (["simulate", "--duration", "0.0005", "-q", "--out", str(out)],
                     ["compare", "--duration", "0.0005", "-q", "--out", str(out)],
                     ["sweep", "--n", "2", "--duration", "0.0005", "--quiet", "--out", str(out)],
                     ["tune", "--quick", "--iterations", "1", "-q", "--out", str(out)]):
            with pytest.raises(SystemExit) as info:
                cli.main(argv)
            assert info.value.code == 2
            err = capsys.readouterr().err.strip()
            assert "--out" in err and "file" in err and "Traceback" not in err
    assert afile.read_text() == "x"


@pytest.mark.parametrize("argv", [["simulate", "--controller", "C4", "--out", "x"], ["simulate"],
                                  ["simulate", "--out", "x", "--duration", "abc"], ["nosuchcommand"], [],
                                  ["sweep", "--out", "x", "--devices", "0"], ["sweep", "--out", "x", "--devices", "-1"],
                                  ["tune", "--out", "x", "--devices", "0"]])
def test_bad_command_line_exits_2(argv, capsys):
    with pytest.raises(SystemExit) as info:
        cli.main(argv)
    assert info.value.code == 2
    assert "usage:" in capsys.readouterr().err


def test_python_dash_m_help():
    r = subprocess.run([sys.executable, "-m", "hydrojax", "--help"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "usage: hydrojax" in r.stdout and "simulate" in r.stdout and "compare" in r.stdout
    r = subprocess.run([sys.executable, "-m", "hydrojax", "simulate", "--help"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 0, r.stderr
    assert "--controller" in r.stdout and "--record-every" in r.stdout and "--no-noise" in r.stdout


def test_installed_command_runs_in_float64_in_a_fresh_process(run_dir, tmp_path):
    """The CLI enables x64 itself (no conftest in a user's shell): run_dir's command, run in a
    fresh process, writes run_dir's trajectory bit for bit. (The fixture's own programs: the
    process reads the closed loop the fixture compiled from the test run's XLA compilation
    cache, tests/conftest.py, rather than compiling it again: most of its compile time.)"""
    out = tmp_path / "fresh"
    r = subprocess.run([sys.executable, "-m", "hydrojax", "simulate", "--duration", str(DURATION), "--controller",
                        "C1", "--seed", "3", "--noise", "-q", "--out", str(out)], capture_output=True, text=True,
                       timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    tr, ref = io.load_npz(out / "trajectory.npz"), io.load_npz(run_dir / "trajectory.npz")
    assert tr["q"].dtype == np.float64 and tr["q"].shape == (N + 1, 2)
    assert set(tr) == set(ref) and all(np.array_equal(tr[k], ref[k]) for k in ref)
    assert "| metric | link | C1 |" in r.stdout


# --- plug-in subcommands (sweep, tune) ----------------------------------------------------

def test_plugins_register_without_editing_the_cli(monkeypatch, capsys):
    seen = {}

    def handler(args):
        seen["cfg"] = cli.config_from_args(args)
        return 3

    def add_fake_parser(sub):
        p = sub.add_parser("fake", help="a plug-in")
        cli.add_sim_options(p, ("duration", "seed"))
        p.set_defaults(func=handler)
        return p

    good = types.ModuleType("fake_plugin_mod")
    good.add_fake_parser = add_fake_parser
    monkeypatch.setitem(sys.modules, "fake_plugin_mod", good)
    monkeypatch.setattr(cli, "PLUGINS", (("fake_plugin_mod", "add_fake_parser", "fake"),
                                         ("hydrojax._no_such_module", "add_x_parser", "absent"),
                                         ("no_such_package_xyz.cli", "add_x_parser", "unwritten"),
                                         ("json", "add_json_parser", "broken")))
    with pytest.raises(SystemExit) as info:  # the handler's status is the exit status
        cli.main(["fake", "--duration", "0.5", "--seed", "11"])
    assert info.value.code == 3
    assert seen["cfg"].sim["duration"] == 0.5 and seen["cfg"].sim["seed"] == 11
    helptext = cli.build_parser().format_help()
    # a plug-in whose package is not written yet (tuning.cli without tuning) is skipped too
    assert "fake" in helptext and "broken" in helptext and "absent" not in helptext and "unwritten" not in helptext
    with pytest.raises(SystemExit) as info:  # a plug-in that fails to load says so, exit 1
        cli.main(["broken"])
    assert info.value.code == 1 and "json" in capsys.readouterr().err
    with pytest.raises(SystemExit) as info:  # a bad config in a plug-in: exit 2 like everywhere
        cli.main(["fake", "--duration", "0"])
    assert info.value.code == 2 and "duration" in capsys.readouterr().err


# --- figures (hydrojax.plots) on synthetic records: they draw the arrays they claim to ---------

def _fake_results(n=2, T=301, controllers=("C1", "C2", "C3")):
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 3.0, T)
    cfg = hj.default_config() if n == 2 else hj.default_config("one_link")
    out = {}
    for i, c in enumerate(controllers):
        rec = {k: rng.normal(size=(T, n)) for k in ARRAYS if k != "t"}
        rec["t"] = t
        rec["tau"] = 30.0 * rec["tau"]
        rec["usat"] = np.clip(rec["tau"], -10.0, 10.0)
        metrics = {"max_abs_tau": np.abs(rec["tau"]).max(0).tolist()}
        out[c] = hj.Result(controller=c, records=rec, metrics=metrics, config=cfg, seed=0)
    return out


def test_figures_plot_the_named_signals():
    from hydrojax import plots
    rs = _fake_results()
    r = rs["C1"].records
    fig = plots.figure_tracking_error(rs, 1)
    top, low = fig.axes[0], fig.axes[1]
    for line, c in zip(top.lines, ("C1", "C2", "C3")):
        assert np.array_equal(line.get_ydata(), rs[c].records["e1"][:, 1])
    m = r["t"] >= 2.0  # 3 s run: zoom after 2 s
    assert np.array_equal(low.lines[0].get_xdata(), r["t"][m])
    fig = plots.figure_state_estimates(rs["C1"], 0)
    p = rs["C1"].config.plant
    zeta3 = p["Aa"][0] * r["Pa"][:, 0] - p["Ab"][0] * r["Pb"][:, 0]
    assert np.array_equal(fig.axes[2].lines[0].get_ydata(), zeta3)
    assert np.array_equal(fig.axes[3].lines[0].get_ydata(), (r["zhat3"][:, 0] - zeta3)[m])
    fig = plots.figure_disturbance_estimates(rs["C1"], 1)
    assert np.array_equal(fig.axes[0].lines[1].get_ydata(), r["F2hat"][:, 1] + r["zhate2"][:, 1])
    assert np.array_equal(fig.axes[2].lines[1].get_ydata(),
                          r["F3hat"][:, 1] + r["Fdchat"][:, 1] + r["zhate3"][:, 1])
    assert np.array_equal(fig.axes[2].lines[0].get_ydata(), r["lumped3"][:, 1])
    # Fig. 4: zhat2 against qdot (the error on the right), zhat3 against zeta3 of the true plant's areas
    fig = plots.figure_state_estimates(rs["C1"], 0)
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_ydata(), r["qdot"][:, 0])
    np.testing.assert_array_equal(fig.axes[0].lines[1].get_ydata(), r["zhat2"][:, 0])
    np.testing.assert_array_equal(fig.axes[1].lines[0].get_ydata(), (r["zhat2"][:, 0] - r["qdot"][:, 0])[m])
    perturbed = dataclasses.replace(rs["C1"], config=rs["C1"].config.with_values({"plant": {"Aa": [2e-3, 2e-4]}}))
    np.testing.assert_array_equal(plots.figure_state_estimates(perturbed, 1).axes[2].lines[0].get_ydata(),
                                  2e-4 * r["Pa"][:, 1] - p["Ab"][1] * r["Pb"][:, 1])
    fig = plots.figure_disturbance_estimates(rs["C1"], 1)
    np.testing.assert_array_equal(fig.axes[0].lines[0].get_ydata(), r["lumped2"][:, 1])
    # Fig. 8-9: each network output of the link asked for, whole run and zoom
    fig = plots.figure_network_estimates(rs["C1"], 1)
    for row, key in enumerate(("F2hat", "F3hat", "Fdchat")):
        np.testing.assert_array_equal(fig.axes[2 * row].lines[0].get_ydata(), r[key][:, 1])
        np.testing.assert_array_equal(fig.axes[2 * row + 1].lines[0].get_ydata(), r[key][m, 1])
    fig = plots.figure_control_inputs(rs["C1"])
    for j in (0, 1):  # tau and usat of each link on its own axes
        np.testing.assert_array_equal(fig.axes[j].lines[0].get_ydata(), r["tau"][:, j])
        np.testing.assert_array_equal(fig.axes[j].lines[1].get_ydata(), r["usat"][:, j])
    assert fig.axes[0].get_ylim() == (-13.0, 13.0)
    assert f"{rs['C1'].metrics['max_abs_tau'][0]:.3g} V over every step" in fig.axes[0].lines[0].get_label()
    # zeta3 is a force on the cylinder of link 1 and a torque on the vane motor of link 2
    assert plots.figure_state_estimates(rs["C1"], 0).axes[2].get_ylabel().endswith("[N]")
    assert plots.figure_state_estimates(rs["C1"], 1).axes[2].get_ylabel().endswith("[N m]")


def test_zoom_starts_at_2_s_or_at_half_a_run_not_longer_than_that():
    from hydrojax import plots
    assert plots.zoom_start(np.linspace(0.0, 3.0, 31)) == 2.0
    assert plots.zoom_start(np.linspace(0.0, 2.0, 21)) == 1.0  # not longer than 2 s: half of it
    assert plots.zoom_start(np.linspace(0.0, 1.0, 11)) == 0.5


def test_figure_legends_labels_and_titles_carry_the_plotted_window_and_link():
    """The numbers in the legends are those of the zoom window's samples, every panel's
    unit is its channel's, the zoom panels of Fig. 6-7 show truth and estimate (not their
    difference), and each title names its figure's number."""
    from hydrojax import plots
    rs = _fake_results()
    r = rs["C1"].records
    m = r["t"] >= 2.0
    fig = plots.figure_tracking_error(rs, 1)
    em = r["e1"][m, 1]
    assert f"RMS {np.sqrt(np.mean(em ** 2)):.2e} rad, max {np.max(np.abs(em)):.2e} rad" in \
        fig.axes[1].lines[0].get_label()
    assert fig._suptitle.get_text().startswith("Fig. 3:")
    fig = plots.figure_state_estimates(rs["C1"], 1)
    assert fig._suptitle.get_text().startswith("Fig. 5:")
    err = (r["zhat3"][:, 1] - (rs["C1"].config.plant["Aa"][1] * r["Pa"][:, 1]
                               - rs["C1"].config.plant["Ab"][1] * r["Pb"][:, 1]))[m]
    assert f"(RMS {np.sqrt(np.mean(err ** 2)):.3g} N m)" in fig.axes[3].lines[0].get_label()
    fig = plots.figure_disturbance_estimates(rs["C1"], 0)
    assert fig._suptitle.get_text().startswith("Fig. 6:")
    est = (r["F2hat"][:, 0] + r["zhate2"][:, 0], r["F3hat"][:, 0] + r["Fdchat"][:, 0] + r["zhate3"][:, 0])
    for row, (truth, e) in enumerate(zip((r["lumped2"][:, 0], r["lumped3"][:, 0]), est)):
        zoom = fig.axes[2 * row + 1]
        np.testing.assert_array_equal(zoom.lines[0].get_xydata(), np.column_stack([r["t"][m], truth[m]]))
        np.testing.assert_array_equal(zoom.lines[1].get_xydata(), np.column_stack([r["t"][m], e[m]]))
    assert fig.axes[1].get_ylabel() == "velocity channel, link 1 [rad/s$^2$]"
    assert fig.axes[3].get_ylabel() == "pressure channel, link 1 [N/s]"
    assert plots.figure_disturbance_estimates(rs["C1"], 1).axes[3].get_ylabel() == "pressure channel, link 2 [N m/s]"
    fig = plots.figure_network_estimates(rs["C1"], 1)
    assert fig._suptitle.get_text().startswith("Fig. 9:")
    assert [fig.axes[k].get_ylabel() for k in (0, 2, 4)] == \
        ["F2hat, link 2 [rad/s$^2$]", "F3hat, link 2 [N m/s]", "Fdchat, link 2 [N m/s]"]


def test_control_input_figure_draws_each_links_limits_and_peak():
    from hydrojax import plots
    rs = _fake_results()
    res = dataclasses.replace(rs["C1"], config=rs["C1"].config.with_values(
        {"gains": {"u_lo": [-8.0, -10.0], "u_hi": [9.0, 10.0]}}))
    fig = plots.figure_control_inputs(res)
    tau = res.records["tau"]
    for j, (lo, hi) in enumerate(((-8.0, 9.0), (-10.0, 10.0))):
        assert [float(ln.get_ydata()[0]) for ln in fig.axes[j].lines[2:]] == [lo, hi]
        assert fig.axes[j].get_ylim() == (-1.3 * max(-lo, hi), 1.3 * max(-lo, hi))
        assert f"max |tau| {res.metrics['max_abs_tau'][j]:.3g} V over every step" in fig.axes[j].lines[0].get_label()
        assert [t.get_text() for t in fig.axes[j].get_legend().get_texts()][1] == "usat"
        assert fig.axes[j].get_ylabel() == f"valve input, link {j + 1} [V]"
        assert [(ln.get_linestyle(), ln.get_color()) for ln in fig.axes[j].lines[2:]] == [("--", "tab:red")] * 2
    # without metrics (an older run): the peak of the plotted samples, of |tau|
    bare = dataclasses.replace(res, metrics=None, records=dict(res.records, tau=-np.abs(tau)))
    fig = plots.figure_control_inputs(bare)
    for j in (0, 1):
        assert f"max |tau| {np.abs(tau[:, j]).max():.3g} V over the plotted samples" in \
            fig.axes[j].lines[0].get_label()


def test_each_figure_file_draws_its_own_link():
    """FIGURES' link-2 entries draw link 2 (index 1), the link-1 ones link 1."""
    from hydrojax import plots
    rs = _fake_results()
    r = rs["C1"].records
    for stem, draw in plots.FIGURES.items():
        if stem == "fig10_control_inputs":
            continue
        j = 1 if stem.endswith("_link2") else 0
        fig = draw(rs, "C1")
        first = fig.axes[0].lines[0].get_ydata()
        want = {"tracking": r["e1"], "state": r["qdot"], "disturbance": r["lumped2"],
                "network": r["F2hat"]}[stem.split("_")[1]][:, j]
        np.testing.assert_array_equal(first, want, err_msg=stem)
    for stem, draw in plots.FIGURES.items():  # Fig. 4-10 draw the controller asked for
        if not stem.startswith(("fig02", "fig03")):
            assert draw(rs, "C2")._suptitle.get_text().endswith(" under C2"), stem


def test_save_figure_writes_the_suffixs_format_at_its_dpi_without_a_version(tmp_path):
    """A PNG at 130 dpi (the figure's inches x 130 pixels) with no Software entry (so the
    bytes do not depend on the matplotlib version string); another suffix, that format."""
    from hydrojax import plots
    fig, axes = plots.new_figure(figsize=(4.0, 3.0))
    axes[0, 0].plot([0.0, 1.0], [1.0, 0.0])
    data = plots.save_figure(fig, tmp_path / "a.png").read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    assert (int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")) == (520, 390)
    assert b"Software" not in data and b"matplotlib" not in data.lower()
    tagged = plots.save_figure(fig, tmp_path / "m.png", metadata={"Author": "hydrojax tests"}).read_bytes()
    assert b"Author" in tagged and b"hydrojax tests" in tagged  # the caller's metadata, not replaced
    assert plots.save_figure(fig, tmp_path / "b").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # no suffix: a PNG
    svg = plots.save_figure(fig, tmp_path / "a.svg").read_text()
    assert "<svg" in svg


def test_paper_figures_writes_nine_pngs_and_checks_its_input(tmp_path):
    from hydrojax import plots
    paths = plots.paper_figures(_fake_results(), tmp_path / "f")
    assert [p.stem for p in paths] == list(plots.FIGURES)
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)
    assert not list((tmp_path / "f").glob(".*"))  # no temp files left behind
    one = plots.paper_figures(_fake_results(n=1), tmp_path / "one")  # a one-joint arm has no link 2
    assert [p.stem for p in one] == [s for s in plots.FIGURES if not s.endswith("link2")]
    with pytest.raises(ValueError, match="C1"):
        plots.paper_figures(_fake_results(controllers=("C2", "C3")), tmp_path / "x")
    with pytest.raises(ValueError, match="fig99"):
        plots.paper_figures(_fake_results(), tmp_path / "x", names=["fig99"])
    with pytest.raises(ValueError, match="^no results to plot$"):
        plots.paper_figures({}, tmp_path / "x")
    # a subset, in figure order (as the docstring says) whatever the order asked, each once
    stems = list(plots.FIGURES)
    some = plots.paper_figures(_fake_results(), tmp_path / "s", names=[stems[4], stems[1], stems[4]])
    assert [p.stem for p in some] == [stems[1], stems[4]]
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == sorted(f"{s}.png" for s in (stems[1], stems[4]))


def test_control_input_and_estimate_figures_take_the_limits_and_name_of_their_own_run():
    """A C2 run: Fig. 10 draws C2's own [u_lo, u_hi] (its section over the shared gains), spans
    1.3 x the larger of |u_lo| and |u_hi| (here |u_lo| on link 1), and every title names C2."""
    from hydrojax import plots
    rs = _fake_results()
    cfg = rs["C2"].config.with_values({"C2": {"u_lo": [-12.0, -6.0], "u_hi": [9.0, 7.0]}})
    fig = plots.figure_control_inputs(dataclasses.replace(rs["C2"], config=cfg))
    assert fig._suptitle.get_text() == "Fig. 10: control inputs under C2"
    for j, (lo, hi) in enumerate(((-12.0, 9.0), (-6.0, 7.0))):
        assert [float(ln.get_ydata()[0]) for ln in fig.axes[j].lines[2:]] == [lo, hi]
        assert fig.axes[j].get_ylim() == (-1.3 * max(-lo, hi), 1.3 * max(-lo, hi))
    assert plots.figure_state_estimates(rs["C2"], 1)._suptitle.get_text() == \
        "Fig. 5: state estimation of link 2 under C2"
    assert plots.figure_disturbance_estimates(rs["C3"], 0)._suptitle.get_text() == \
        "Fig. 6: disturbance estimation of link 1 under C3"
    assert plots.figure_network_estimates(rs["C2"], 0)._suptitle.get_text() == \
        "Fig. 8: function estimation of link 1 under C2"


def test_zoom_panel_keeps_two_samples_and_shows_the_whole_run_with_fewer():
    from hydrojax import plots
    rs = _fake_results(T=4)  # t = 0, 1, 2, 3: the zoom after 2 s keeps t = 2 and 3
    np.testing.assert_array_equal(plots.figure_tracking_error(rs, 0).axes[1].lines[0].get_xdata(), [2.0, 3.0])
    t = np.array([0.0, 1.0, 1.5, 2.5])  # one sample after 2 s: the zoom panel shows the whole run
    short = {c: dataclasses.replace(r, records=dict(r.records, t=t)) for c, r in rs.items()}
    np.testing.assert_array_equal(plots.figure_tracking_error(short, 0).axes[1].lines[0].get_xdata(), t)
    np.testing.assert_array_equal(plots.figure_network_estimates(short["C1"], 0).axes[1].lines[0].get_xdata(), t)


def test_paper_figures_names_the_controller_whose_run_kept_no_records(tmp_path):
    from hydrojax import plots
    rs = _fake_results()
    rs["C2"] = dataclasses.replace(rs["C2"], records=None)
    with pytest.raises(ValueError, match=r"^C2: the run kept no records"):
        plots.paper_figures(rs, tmp_path / "f")
    assert not (tmp_path / "f").exists()


def _short(rs, T=1.0):
    """The same runs over [0, T] s (T <= 2 s: the zoom starts at T / 2)."""
    return {c: dataclasses.replace(r, records=dict(r.records, t=np.linspace(0.0, T, r.records["t"].size)))
            for c, r in rs.items()}


def test_tracking_error_figure_names_each_controllers_line_its_link_and_window():
    """Fig. 3: each line labelled and coloured as its controller (C1 blue, C2 orange, C3 green, the
    sweep plots' order), both panels in rad of link 2, the time axis on the lower panel only, the
    zoom's window in its title and the caption, and a constrained layout (the caption stays in)."""
    from matplotlib.layout_engine import ConstrainedLayoutEngine

    from hydrojax import plots
    rs = _fake_results()
    fig = plots.figure_tracking_error(rs, 1)
    top, low = fig.axes
    assert [t.get_text() for t in top.get_legend().get_texts()] == ["C1", "C2", "C3"]
    colours = ["tab:blue", "tab:orange", "tab:green"]
    for ax in (top, low):
        assert [ln.get_color() for ln in ax.lines[:3]] == colours
        assert ax.get_ylabel() == "e1 link 2 [rad]"
    assert [plots.COLORS[c] for c in ("C1", "C2", "C3")] == colours
    assert (top.get_xlabel(), low.get_xlabel()) == ("", "t [s]")
    assert (top.get_title(), low.get_title()) == ("whole run", "zoom: t >= 2 s")
    caption = fig._supxlabel.get_text()
    assert caption.startswith("e1 = q2 - q2d of the true angle") and "Lower panel: t >= 2 s," in caption
    assert isinstance(fig.get_layout_engine(), ConstrainedLayoutEngine)
    assert plots.figure_tracking_error(_short(rs), 0).axes[1].get_title() == "zoom: t >= 0.5 s"


def test_estimate_figures_label_their_error_panels_colours_titles_and_captions():
    """Fig. 5 of a C2 run: the right panels are the estimation errors (their unit, a zero line
    there only), the estimates in C2's colour, the titles on the top row with the run's own zoom
    start, and each caption names its actuator and the figure of the same link."""
    from hydrojax import plots
    rs = _fake_results()
    fig = plots.figure_state_estimates(rs["C2"], 1)
    assert [ax.get_ylabel() for ax in fig.axes] == ["velocity, link 2 [rad/s]", "estimation error [rad/s]",
                                                    "zeta3, link 2 [N m]", "estimation error [N m]"]
    assert [ax.get_title() for ax in fig.axes] == ["whole run", "estimation error, t >= 2 s", "", ""]
    assert [len(ax.lines) for ax in fig.axes] == [2, 2, 2, 2]
    for k in (1, 3):  # the error, then its zero line
        assert list(fig.axes[k].lines[1].get_ydata()) == [0.0, 0.0]
    for ax, ln in ((0, 1), (1, 0), (2, 1), (3, 0)):
        assert fig.axes[ax].lines[ln].get_color() == "tab:orange"
    assert "(actuator torque)" in fig._supxlabel.get_text()
    assert "(actuator force)" in plots.figure_state_estimates(rs["C2"], 0)._supxlabel.get_text()
    assert plots.figure_state_estimates(_short(rs)["C1"], 0).axes[1].get_title() == "estimation error, t >= 0.5 s"
    fig = plots.figure_disturbance_estimates(rs["C1"], 1)
    assert [ax.get_title() for ax in fig.axes] == ["whole run", "zoom: t >= 2 s", "", ""]
    assert "(the networks alone: Fig. 9)" in fig._supxlabel.get_text()
    assert "(the networks alone: Fig. 8)" in plots.figure_disturbance_estimates(rs["C1"], 0)._supxlabel.get_text()
    fig = plots.figure_network_estimates(rs["C1"], 1)
    assert fig._supxlabel.get_text().endswith("Their sums with the extended states are in Fig. 7.")
    assert [ax.get_title() for ax in fig.axes[:2]] == ["whole run", "zoom: t >= 2 s"]


def test_figures_leave_no_pyplot_figure_open_and_new_figure_passes_its_subplot_options():
    import matplotlib.pyplot as plt

    from hydrojax import plots
    before = plt.get_fignums()
    rs = _fake_results()
    for draw in plots.FIGURES.values():
        draw(rs, "C1")
    fig, axes = plots.new_figure(2, 1, sharex=True)
    assert plt.get_fignums() == before  # no figure in pyplot's list: nothing to close, nothing leaks
    assert axes.shape == (2, 1) and axes[0, 0].get_shared_x_axes().joined(axes[0, 0], axes[1, 0])


def test_ctrl_c_in_the_process_itself_exits_130_at_once(tmp_path):
    """As the script (argv from sys.argv), Ctrl-C ends the process with 130 and one line,
    through os._exit: not through an interpreter shutdown under XLA's running threads.
    An atexit handler shows the shutdown was skipped."""
    code = ("import atexit, sys\n"
            "atexit.register(lambda: print('SHUTDOWN', flush=True))\n"
            "from hydrojax import cli\n"
            "def interrupted(args):\n"
            "    raise KeyboardInterrupt\n"
            "cli._simulate = interrupted\n"
            f"sys.argv = ['hydrojax', 'simulate', '--out', {str(tmp_path / 'o')!r}, '-q']\n"
            "cli.main()\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 130, r.stderr
    assert r.stderr.strip() == "hydrojax simulate: interrupted" and "SHUTDOWN" not in r.stdout


@pytest.mark.parametrize("lines", [3, 100000])
def test_a_reader_that_left_ends_the_process_quietly_with_141(tmp_path, lines):
    """`hydrojax simulate ... | head -1`: once the reader exits, the next write raises
    BrokenPipeError.  The process ends with 141 (a shell's status for a tool SIGPIPE
    killed) and nothing on stderr: no "[Errno 32] Broken pipe" and, for lines still
    buffered when the command returns, no "Exception ignored" from the interpreter's
    final flush of stdout."""
    code = ("import sys\n"
            "from hydrojax import cli\n"
            "def chatty(args):\n"
            f"    for i in range({lines}):\n"
            "        print('line', i)\n"
            "cli._simulate = chatty\n"
            f"sys.argv = ['hydrojax', 'simulate', '--out', {str(tmp_path / 'o')!r}, '-q']\n"
            "cli.main()\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}  # a pipe's stdout is buffered
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            env=env)
    proc.stdout.close()  # the reader leaves before the first line
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == cli.BROKEN_PIPE_STATUS == 141, err
    assert err == ""


def test_a_reader_that_left_is_status_141_for_an_embedding_caller_too(monkeypatch, capsys, tmp_path):
    def reader_left(args):
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(cli, "_simulate", reader_left)
    with pytest.raises(SystemExit) as info:
        cli.main(["simulate", "--out", str(tmp_path / "o"), "-q"])
    assert info.value.code == 141 and capsys.readouterr().err == ""


def test_a_failure_that_is_not_bad_input_exits_1_and_ctrl_c_130(monkeypatch, capsys, tmp_path):
    """The documented exit statuses: an OSError (a full disk) is status 1, not 2 (which says
    "your input is wrong"), with one line on stderr; Ctrl-C is 130."""
    def full_disk(args):
        raise OSError(28, "No space left on device")

    def interrupted(args):
        raise KeyboardInterrupt

    def bad_input(args):  # a handler's own refusal (the plug-in contract): status 2, one line
        raise cli.CLIError("--block must be >= 1")

    for handler, code, needle in ((full_disk, 1, "hydrojax simulate: error: [Errno 28] No space left on device"),
                                  (bad_input, 2, "hydrojax simulate: error: --block must be >= 1"),
                                  (interrupted, 130, "hydrojax simulate: interrupted")):
        monkeypatch.setattr(cli, "_simulate", handler)
        with pytest.raises(SystemExit) as info:
            cli.main(["simulate", "--out", str(tmp_path / "o"), "-q"])
        assert info.value.code == code
        err = capsys.readouterr().err
        assert err.strip() == needle and "Traceback" not in err


def test_version_prints_the_package_version_and_exits_0(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"hydrojax {hj.__version__}"


def test_a_compare_stopped_while_drawing_leaves_no_earlier_comparison_beside_it(tmp_path, monkeypatch):
    """compare into the folder of an earlier one, stopped while its figures are drawn: the
    earlier comparison's figures, runs and metrics.md (the mark of a finished comparison)
    are gone before the first new file is written, never left beside the new numbers."""
    from hydrojax import cli as hcli
    from hydrojax import plots

    out = tmp_path / "cmp"
    (out / "C1").mkdir(parents=True)
    for f in ("metrics.md", "metrics.json", "config.toml", "fig04_old.png", "C1/trajectory.npz", "C1/metrics.json",
              "C1/config.toml"):
        (out / f).write_text("the earlier comparison's")
    (out / "notes.txt").write_text("the user's")
    runs = _fake_results()
    monkeypatch.setattr(hj, "compare", lambda cfg, progress=True: runs)
    monkeypatch.setattr(hcli, "format_metrics_table", lambda m: "table")
    monkeypatch.setattr(hcli, "paper_claim", lambda *a: (True, []))

    class Stop(Exception):
        pass

    def stop(runs_, folder):
        assert not (folder / "metrics.md").exists() and not (folder / "fig04_old.png").exists()
        raise Stop

    monkeypatch.setattr(plots, "paper_figures", stop)
    with pytest.raises(Stop):
        hcli.main(["compare", "--duration", "0.0005", "-q", "--out", str(out)])
    assert not (out / "metrics.md").exists() and not (out / "fig04_old.png").exists()
    assert (out / "notes.txt").read_text() == "the user's"
    assert json.loads((out / "C1" / "metrics.json").read_text())["controller"] == "C1"  # the new run's
    assert sorted(p.name for p in (out / "C1").iterdir()) == ["config.toml", "metrics.json", "trajectory.npz"]


def test_sim_options_refuse_an_unknown_name_and_make_the_required_ones_required(capsys):
    """add_sim_options (the plug-in contract): a [sim] key it does not expose is a ValueError
    naming it; an option in ``required`` must be given (argparse: exit 2)."""
    with pytest.raises(ValueError, match=r"unknown \[sim\] option\(s\) \['arm'\]"):
        cli.add_sim_options(cli.ArgumentParser(), ("seed", "arm"))
    p = cli.add_sim_options(cli.ArgumentParser(prog="x"), ("seed", "dt"), required=("seed",))
    assert p.parse_args(["--seed", "0"]).seed == 0 and p.parse_args(["--seed", "0"]).dt is None
    with pytest.raises(SystemExit) as info:
        p.parse_args(["--dt", "1e-4"])
    assert info.value.code == 2 and "--seed" in capsys.readouterr().err


def test_paper_claim_needs_each_controller_strictly_below_the_next():
    """C1 < C2 < C3 on every link: a tie is a violation, and so is C3 below C2 where C1 is
    below both (each neighbouring pair is compared, not only against C1)."""
    good = {c: {"rms_e1_late": [v, v], "max_abs_e1_after_2s": [2 * v, 2 * v], "finite": True,
                "p_min": 0.0, "p_max": 5e6} for c, v in (("C1", 1.0), ("C2", 2.0), ("C3", 3.0))}
    tie = json.loads(json.dumps(good))
    tie["C2"]["rms_e1_late"][0] = 1.0
    holds, why = cli.paper_claim(tie, 0.0, 5e6)
    assert not holds and why == ["rms_e1_late link 1: C1 1.000e+00 >= C2 1.000e+00"]
    swapped = json.loads(json.dumps(good))
    swapped["C3"]["max_abs_e1_after_2s"][1] = 3.0  # C1 2 < C3 3 < C2 4
    holds, why = cli.paper_claim(swapped, 0.0, 5e6)
    assert not holds and why == ["max_abs_e1_after_2s link 2: C2 4.000e+00 >= C3 3.000e+00"]


def test_compare_checks_the_claim_on_runs_of_4_s_against_the_true_plants_pressures(tmp_path, monkeypatch):
    """The claim is checked from CLAIM_MIN_DURATION = 4 s on (not below), its pressure
    bounds those of [plant] (the pressures the run had), not of the controller's [nominal]."""
    from hydrojax import plots
    runs = _fake_results()
    seen = []
    monkeypatch.setattr(hj, "compare", lambda cfg, progress=True: runs)
    monkeypatch.setattr(cli, "format_metrics_table", lambda m: "table")
    monkeypatch.setattr(cli, "paper_claim", lambda m, Pr, Ps: seen.append((Pr, Ps)) or (True, []))
    monkeypatch.setattr(plots, "paper_figures", lambda runs_, folder: [])
    f = tmp_path / "c.toml"
    f.write_text("[plant]\nPr = 2.0e5\nPs = 4.5e6\n")
    for duration, checked in (("4", True), ("3.9999", False)):
        out = tmp_path / duration
        assert cli.main(["compare", "--config", str(f), "--duration", duration, "-q", "--out", str(out)]) == 0
        md = (out / "metrics.md").read_text()
        assert ("The paper's claim holds" in md) == checked and ("is not checked" in md) == (not checked)
    assert seen[0] == (2.0e5, 4.5e6)


def test_quiet_turns_the_progress_bar_off_and_compare_takes_dtype(tmp_path, monkeypatch):
    """simulate and compare show a progress bar unless -q; compare takes --dtype as simulate does."""
    class Reached(Exception):
        pass

    seen = []

    def spy(cfg, progress=None):
        seen.append((cfg.sim["dtype"], progress))
        raise Reached

    monkeypatch.setattr(hj, "simulate", spy)
    monkeypatch.setattr(hj, "compare", spy)
    for command in ("simulate", "compare"):
        for extra in ([], ["-q", "--dtype", "float32"]):
            with pytest.raises(Reached):
                cli.main([command, "--out", str(tmp_path / command), *extra])
    assert seen == [("float64", True), ("float32", False)] * 2


def test_metrics_table_of_a_one_link_arm_and_of_a_run_that_failed_beside_one_that_did_not():
    """One row per link the metrics have (a one_link arm: link 1 only), and the failure row
    where any run failed: the failed run's reason and time, an empty cell for the other."""
    ok = {"rms_e1": [1e-3], "rms_e1_late": [3e-4], "max_abs_e1_after_2s": [5e-4], "sat_fraction": [0.25],
          "max_abs_tau": [12.0], "finite": True, "p_min": 1.5e5, "p_max": 4.25e6, "fail_reason": "ok",
          "fail_time": None}
    bad = dict(ok, finite=False, fail_reason="runaway joint rate", fail_time=0.0123)
    table = cli.format_metrics_table({"C1": ok, "C2": bad})
    assert "| RMS e1, whole run [rad] | 1 | 1.000e-03 | 1.000e-03 |" in table
    assert "| 2 |" not in table
    assert "| finite | | yes | **no** |" in table
    assert "| failure | |  | runaway joint rate at t = 0.0123 s |" in table
    assert "failure" not in cli.format_metrics_table({"C1": ok})


def test_run_summary_says_each_sim_setting_away_from_its_default():
    cfg = hj.default_config().with_sim(duration=0.5, dt=5e-5, noise=False, seed=7, dtype="float32", record_every=5)
    assert cli._run_summary(cfg) == "duration 0.5 s, dt 5e-05 s, noise off, seed 7, float32, record every 5 step(s)"
    assert "noise on, seed 0, float64, record every 1 step(s)" in cli._run_summary(hj.default_config())


def test_paper_claim_flags_a_pressure_below_the_return_pressure():
    """[Pr, Ps] has two ends: a chamber pressure below Pr is a violation as one above Ps is."""
    good = {c: {"rms_e1_late": [v, v], "max_abs_e1_after_2s": [2 * v, 2 * v], "finite": True,
                "p_min": 2e5, "p_max": 4e6} for c, v in (("C1", 1.0), ("C2", 2.0), ("C3", 3.0))}
    assert cli.paper_claim(good, 1e5, 5e6) == (True, [])
    low = json.loads(json.dumps(good))
    low["C2"]["p_min"] = 5e4
    holds, why = cli.paper_claim(low, 1e5, 5e6)
    assert not holds and why == ["C2 pressures [5e+04, 4e+06] Pa leave [Pr, Ps] = [1e+05, 5e+06]"]
    assert cli.paper_claim(dict(good, C2=dict(good["C2"], p_min=1e5)), 1e5, 5e6)[0]  # Pr itself is inside
