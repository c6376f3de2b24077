"""Atomic writes (hydrojax.io): a result is either the old file or the whole new one, never
a half-written one; no temp file is left behind; results are ordinary files (umask);
an output folder that cannot be written is refused naming the option."""
import io as _stdio
import os
import stat
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

import hydrojax as hj
from hydrojax import io


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def test_a_write_that_fails_before_the_rename_keeps_the_old_file_and_no_temp(tmp_path, monkeypatch):
    path = tmp_path / "summary.json"
    path.write_text("old")
    seen = {}

    def failing_replace(src, dst):
        # the data sits complete in a temp file of the same folder when it is renamed
        seen["src"], seen["dst"] = os.fspath(src), os.fspath(dst)
        seen["data"] = open(src, "rb").read()
        raise OSError("disk full")

    monkeypatch.setattr(os, "replace", failing_replace)
    with pytest.raises(OSError, match="disk full"):
        io.atomic_write_text(path, "new contents")
    assert path.read_text() == "old"  # never a partial or direct write
    assert seen["dst"] == os.fspath(path) and os.path.dirname(seen["src"]) == os.fspath(tmp_path)
    assert os.path.basename(seen["src"]).startswith(".summary.json.")  # hidden: no result-like name
    assert seen["data"] == b"new contents"
    assert _leftovers(tmp_path) == []  # the temp file is removed
    monkeypatch.undo()
    io.save_npz(path.with_name("r.npz"), x=np.arange(3))
    io.atomic_write_text(path, "new contents")
    assert path.read_text() == "new contents" and _leftovers(tmp_path) == []
    np.testing.assert_array_equal(io.load_npz(tmp_path / "r.npz")["x"], np.arange(3))


def test_the_data_is_on_disk_before_the_rename(tmp_path, monkeypatch):
    """The temp file is fsynced before it replaces the result: a crash (power loss) right
    after the rename must not leave an empty or partial file under the result's name."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(os, "fsync", lambda fd: (events.append(("fsync", os.fstat(fd).st_ino)), real_fsync(fd))[1])
    monkeypatch.setattr(os, "replace", lambda src, dst: (events.append(("replace", os.stat(src).st_ino)),
                                                         real_replace(src, dst))[1])
    io.atomic_write_text(tmp_path / "summary.json", "new contents")
    replaced = events.index(next(e for e in events if e[0] == "replace"))
    assert ("fsync", events[replaced][1]) in events[:replaced], events


def test_written_files_are_ordinary_files_under_the_umask(tmp_path):
    for umask, mode in ((0o022, 0o644), (0o002, 0o664), (0o077, 0o600)):  # the umask's, not a fixed 0644
        old = os.umask(umask)
        try:
            p = io.atomic_write_text(tmp_path / "a" / f"{umask:o}.txt", "x")  # missing folders are created
        finally:
            os.umask(old)
        assert stat.S_IMODE(p.stat().st_mode) == mode, oct(umask)  # not mkstemp's 0600


def _owner_bits_access(monkeypatch):
    """os.access as a user (not root) sees permissions: the owner's bits decide."""
    def access(p, mode):
        m = os.stat(p).st_mode
        return all(m & bit for flag, bit in ((os.R_OK, 0o400), (os.W_OK, 0o200), (os.X_OK, 0o100)) if mode & flag)

    monkeypatch.setattr(os, "access", access)


def test_an_out_folder_that_cannot_be_written_is_refused_naming_the_option(tmp_path, monkeypatch):
    _owner_bits_access(monkeypatch)
    ro = tmp_path / "ro"
    (ro / "mine").mkdir(parents=True)
    ro.chmod(0o500)  # readable and enterable, not writable
    try:
        with pytest.raises(hj.ConfigError, match=r"--out .*ro/new: .*ro is not writable"):
            io.check_out_dir(ro / "new")
        with pytest.raises(hj.ConfigError, match=r"--where .*ro is not writable"):
            io.check_out_dir(ro, option="--where")
        # the nearest existing folder decides: a writable one inside it is fine
        assert io.check_out_dir(ro / "mine" / "new") == ro / "mine" / "new"
    finally:
        ro.chmod(0o700)
    assert io.check_out_dir(ro / "new") == ro / "new" and not (ro / "new").exists()


def test_an_out_folder_nothing_can_be_made_in_is_refused_before_any_work(tmp_path, monkeypatch):
    """Permission bits are not the whole story (root passes os.access for /proc, a
    read-only mount): the check makes, and removes, a folder where the results would go."""
    import errno
    import tempfile

    made = []

    def mkdtemp(dir=None, prefix=None, **kw):
        made.append((dir, prefix))
        raise OSError(errno.EROFS, os.strerror(errno.EROFS))

    monkeypatch.setattr(tempfile, "mkdtemp", mkdtemp)
    with pytest.raises(hj.ConfigError, match=r"--out .*ro_mount/new: cannot create anything in .*ro_mount "
                                             r"\(Read-only file system\)"):
        (tmp_path / "ro_mount").mkdir()
        io.check_out_dir(tmp_path / "ro_mount" / "new")
    assert made == [(tmp_path / "ro_mount", ".hydrojax-probe-")]
    monkeypatch.undo()
    assert io.check_out_dir(tmp_path / "ro_mount" / "new") == tmp_path / "ro_mount" / "new"
    assert list((tmp_path / "ro_mount").iterdir()) == []  # the probe leaves nothing behind


def test_an_empty_out_is_not_the_current_folder():
    import argparse
    for empty in ("", "  "):
        with pytest.raises(hj.ConfigError, match="expected a folder name"):
            io.check_out_dir(empty)
        with pytest.raises(argparse.ArgumentTypeError, match="expected a folder name"):
            io.folder_arg(empty)
    assert io.folder_arg("runs/a") == Path("runs/a")


@pytest.mark.parametrize("owner,marker", [("simulate", "trajectory.npz"), ("compare", "metrics.md"),
                                          ("sweep", "sweep.json"), ("sweep", "blocks/manifest.json"),
                                          ("sweep", "realizations.npz"), ("tune", "checkpoint.npz"),
                                          ("tune", "history.csv"), ("tune", "tuned_gains.toml")])
def test_a_folder_of_another_commands_results_is_refused(tmp_path, owner, marker):
    """Writing one command's results into another's folder would mix the files (and
    replace the config.toml that made them): refused, naming the owner; the same
    command (a rerun, a resume) and a folder with none of them are accepted."""
    d = tmp_path / "out"
    (d / marker).parent.mkdir(parents=True, exist_ok=True)
    (d / marker).write_text("x")
    (d / "config.toml").write_text("x")  # every command writes one: it says nothing
    assert io.out_dir_owner(d) == owner
    for command in ("simulate", "compare", "sweep", "tune"):
        if command == owner:
            assert io.check_out_dir(d, command=command) == d
        else:
            with pytest.raises(hj.ConfigError, match=rf"--out {d} holds the results of `hydrojax {owner}`"):
                io.check_out_dir(d, command=command)
    assert io.check_out_dir(d) == d  # no command named: only the folder checks
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("x")
    assert io.out_dir_owner(plain) is None and io.check_out_dir(plain, command="sweep") == plain
    assert io.out_dir_owner(tmp_path / "missing") is None


def _touch(folder, *names):
    for n in names:
        (folder / n).parent.mkdir(parents=True, exist_ok=True)
        (folder / n).write_text(n)


def _files(folder):
    return sorted(p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())


def test_a_rerun_removes_its_own_earlier_files_it_does_not_write_again(tmp_path):
    """clear_outputs: of the command's own files (OUTPUT_FILES) the ones not kept go; a
    compare folder's run folders of a controller not run again go whole; nothing that is
    not the command's (notes, another command's names, blocks/) is touched."""
    d = tmp_path / "sweep"
    _touch(d, "realizations.npz", "traces.npz", "worst_trajectory.png", "sensitivity_rms_e1.png",
           "blocks/block_000000.npz", "notes.txt", "trajectory.npz")
    gone = io.clear_outputs(d, "sweep", keep=["realizations.npz", "sensitivity_rms_e1.png"])
    assert sorted(gone) == ["traces.npz", "worst_trajectory.png"]
    assert _files(d) == ["blocks/block_000000.npz", "notes.txt", "realizations.npz", "sensitivity_rms_e1.png",
                         "trajectory.npz"]
    c = tmp_path / "compare"
    _touch(c, "metrics.md", "metrics.json", "config.toml", "fig02_tracking_errors.png", "fig03_link2.png",
           "C1/trajectory.npz", "C1/metrics.json", "C1/config.toml", "C2/trajectory.npz", "C2/metrics.json",
           "C2/config.toml", "C2/mine.txt", "C3/trajectory.npz", "C3/metrics.json", "C3/config.toml",
           "other/data.csv", "figure.png")
    keep = ["metrics.md", "metrics.json", "config.toml", "fig02_tracking_errors.png"] + [
        f"C1/{f}" for f in io.OUTPUT_FILES["simulate"]]
    io.clear_outputs(c, "compare", keep=keep)
    assert _files(c) == ["C1/config.toml", "C1/metrics.json", "C1/trajectory.npz", "C2/mine.txt", "config.toml",
                         "fig02_tracking_errors.png", "figure.png", "metrics.json", "metrics.md", "other/data.csv"]
    assert not (c / "C3").exists()  # emptied, so removed; C2 keeps the user's file
    # a run stopped after its first file (trajectory.npz, which write_result writes first) is a run too
    _touch(c, "C4/trajectory.npz")
    assert io.clear_outputs(c, "compare", keep=keep) == ["C4/trajectory.npz"] and not (c / "C4").exists()
    # a folder of the user's that is not a run (no metrics.json beside its config.toml) is not touched
    _touch(c, "mine/config.toml")
    io.clear_outputs(c, "compare", keep=keep)
    assert (c / "mine" / "config.toml").is_file()
    assert io.clear_outputs(tmp_path / "missing", "tune") == []


def test_write_result_without_records_leaves_no_earlier_trajectory(tmp_path):
    res = hj.Result(controller="C1", records={"t": np.arange(3.0)}, metrics={"rms_e1": [1.0, 2.0]},
                    config=hj.default_config(), seed=0)
    hj.write_result(res, tmp_path)
    assert (tmp_path / "trajectory.npz").is_file()
    hj.write_result(hj.Result("C1", None, res.metrics, res.config, 3), tmp_path)
    assert _files(tmp_path) == ["config.toml", "metrics.json"]
    assert hj.load_config(tmp_path / "config.toml").sim["seed"] == 3


def test_write_result_refuses_the_folders_simulate_would(tmp_path):
    """The Python writer keeps the command's promise: a sweep's, a tune's or a comparison's
    folder, or a run inside a comparison's, is refused before anything is written (it
    replaced a sweep's config.toml, which then no longer made its realizations)."""
    res = hj.Result(controller="C1", records={"t": np.arange(3.0)}, metrics={"rms_e1": [1.0, 2.0]},
                    config=hj.default_config(), seed=0)
    _touch(tmp_path / "sw", "sweep.json", "config.toml")
    _touch(tmp_path / "tn", "history.csv")
    _touch(tmp_path / "cmp", "metrics.md", "C1/trajectory.npz", "C1/metrics.json", "C1/config.toml")
    for d, owner in (("sw", "sweep"), ("tn", "tune"), ("cmp", "compare")):
        before = {p: p.read_bytes() for p in (tmp_path / d).rglob("*") if p.is_file()}
        with pytest.raises(hj.ConfigError, match=rf"write_result: out_dir .*{d} holds the results of "
                                                 rf"`hydrojax {owner}`"):
            hj.write_result(res, tmp_path / d)
        assert {p: p.read_bytes() for p in (tmp_path / d).rglob("*") if p.is_file()} == before
    with pytest.raises(hj.ConfigError, match=r"cmp/C1 is inside .*cmp, which holds the results of `hydrojax compare`"):
        hj.write_result(res, tmp_path / "cmp" / "C1")
    assert hj.write_result(res, tmp_path / "new") == tmp_path / "new"


def test_a_run_folder_inside_a_compare_folder_is_refused(tmp_path):
    _touch(tmp_path / "cmp", "metrics.md", "C1/trajectory.npz", "C1/metrics.json", "C1/config.toml")
    with pytest.raises(hj.ConfigError, match=r"--out .*cmp/C1 is inside .*cmp, which holds the results of "
                                             r"`hydrojax compare`"):
        io.check_out_dir(tmp_path / "cmp" / "C1", command="simulate")
    for command in ("sweep", "tune"):
        with pytest.raises(hj.ConfigError, match="which holds the results of `hydrojax compare`"):
            io.check_out_dir(tmp_path / "cmp" / "new", command=command)
    assert io.check_out_dir(tmp_path / "cmp", command="compare") == tmp_path / "cmp"
    # without a command only the folder itself is checked (no owner, no enclosing comparison)
    assert io.check_out_dir(tmp_path / "cmp" / "C1") == tmp_path / "cmp" / "C1"


def test_json_results_are_strict_json_with_null_for_non_finite_numbers(tmp_path):
    import json
    p = io.save_json(tmp_path / "m.json", {"a": np.array([1.5, np.nan]), "b": float("inf"), "c": [np.float64(-np.inf)],
                                           "d": {"e": 2}})
    text = p.read_text()
    assert "NaN" not in text and "Infinity" not in text
    assert text == json.dumps({"a": [1.5, None], "b": None, "c": [None], "d": {"e": 2}}, indent=2) + "\n"  # a text file
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-standard JSON {c}")) == {
        "a": [1.5, None], "b": None, "c": [None], "d": {"e": 2}}
    assert "NaN" in io.save_json(tmp_path / "n.json", {"a": float("nan")}, allow_nan=True).read_text()
    # a tuple is a list (an interval's (lo, hi)), numpy scalars plain numbers, keys strings
    p = io.save_json(tmp_path / "t.json",
                     {"ci": (np.float32(0.25), float("nan")), 3: np.int64(7), "ok": np.bool_(True)})
    assert json.loads(p.read_text()) == {"ci": [0.25, None], "3": 7, "ok": True}
    # a numpy integer key (json.dumps takes int keys, not np.int64 ones)
    assert json.loads(io.save_json(tmp_path / "k.json", {np.int64(4): 1.0}).read_text()) == {"4": 1.0}


def test_results_configs_name_the_versions_that_made_them(tmp_path):
    import jax
    cfg = hj.default_config()
    text = cfg.to_result_toml()
    first = text.splitlines()[0]
    assert first.startswith(f"# made by hydrojax {hj.__version__} with jax {jax.__version__}, jaxlib ")
    assert "numpy " + np.__version__ in first
    import platform

    import matplotlib
    import optax
    for part in (f"optax {optax.__version__}", f"matplotlib {matplotlib.__version__}",
                 f"Python {platform.python_version()} ({platform.machine()})"):
        assert part in first, part
    assert io.versions()["machine"] == platform.machine() and io.versions()["python"] == platform.python_version()
    assert text.endswith(cfg.to_toml())  # a comment only: the values and digests are to_toml's
    p = io.atomic_write_text(tmp_path / "config.toml", text)
    assert hj.load_config(p).to_toml() == cfg.to_toml()


def test_a_package_that_is_not_installed_is_left_out_of_the_versions_line(monkeypatch):
    v = dict(io.versions(), optax=None, matplotlib=None)
    monkeypatch.setattr(io, "versions", lambda: v)
    line = io.versions_comment()
    assert "optax" not in line and "matplotlib" not in line and "None" not in line
    assert line == (f"# made by hydrojax {v['hydrojax']} with jax {v['jax']}, jaxlib {v['jaxlib']}, "
                    f"numpy {v['numpy']}, Python {v['python']} ({v['machine']})\n")


def test_load_result_refuses_a_folder_that_is_no_run_naming_what_it_holds(tmp_path):
    _touch(tmp_path / "sw", "sweep.json", "config.toml")
    _touch(tmp_path / "cmp", "metrics.md", "metrics.json", "config.toml")
    for d, what in (("sw", r"it holds the results of `hydrojax sweep`"),
                    ("cmp", r"it holds the results of `hydrojax compare`"),
                    ("none", r"no metrics\.json or config\.toml there")):
        with pytest.raises(hj.ConfigError, match=rf"load_result: .*{d} is not a run's folder \({what}\)"):
            hj.load_result(tmp_path / d)
    res = hj.Result(controller="C2", records=None, metrics={"rms_e1": [1.0, 2.0]}, config=hj.default_config(), seed=4)
    back = hj.load_result(hj.write_result(res, tmp_path / "run"))  # no trajectory: still a run
    assert (back.controller, back.seed, back.records, back.metrics) == ("C2", 4, None, {"rms_e1": [1.0, 2.0]})


# ---------------------------------------------------------------- io: atomic writes

def test_the_whole_data_is_in_the_file_when_it_is_fsynced(tmp_path, monkeypatch):
    """Fsync before flush syncs an empty file (the data still in Python's buffer):
    a power loss right after the rename leaves an empty result."""
    sizes = []
    real_fsync = os.fsync

    def fsync(fd):
        st_ = os.fstat(fd)
        if stat.S_ISREG(st_.st_mode):
            sizes.append(st_.st_size)
        return real_fsync(fd)

    monkeypatch.setattr(os, "fsync", fsync)
    io.atomic_write_text(tmp_path / "summary.json", "new contents")
    assert sizes and sizes[0] == len(b"new contents"), sizes


def test_two_writers_of_one_file_do_not_share_a_temp_file(tmp_path, monkeypatch):
    """A fixed temp name: a second writer of the same result (another process, a
    second sweep into the same --out) truncates and renames the first one's temp file,
    whose own rename then fails (or renames the other's data)."""
    path = tmp_path / "summary.json"
    real_replace = os.replace
    nested = []

    def replace(src, dst):
        if not nested:
            nested.append(1)
            io.atomic_write_text(path, "second")  # another writer, between the first one's write and rename
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    io.atomic_write_text(path, "first")
    assert path.read_text() == "first" and _leftovers(tmp_path) == []


def test_an_interrupted_write_leaves_no_temp_file(tmp_path, monkeypatch):
    """Ctrl-C (KeyboardInterrupt, not an Exception) during a write must not leave
    a .tmp file in the results folder."""
    path = tmp_path / "summary.json"
    path.write_text("old")

    def interrupted(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    with pytest.raises(KeyboardInterrupt):
        io.atomic_write_text(path, "new")
    assert path.read_text() == "old" and _leftovers(tmp_path) == []


def test_the_folder_is_fsynced_after_the_rename(tmp_path, monkeypatch):
    """Without an fsync of the folder after the rename (none, or one before it),
    a power loss can lose the rename: the old result (or none) comes back."""
    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        s = os.fstat(fd)
        events.append(("fsync-dir" if stat.S_ISDIR(s.st_mode) else "fsync-file", s.st_ino))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", None))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    io.atomic_write_text(tmp_path / "summary.json", "x")
    i = events.index(("replace", None))
    assert ("fsync-dir", os.stat(tmp_path).st_ino) in events[i + 1:], events


def test_missing_folders_are_created_at_any_depth(tmp_path):
    """A result two or more folders below an existing one (--out a/b/c)."""
    p = io.atomic_write_text(tmp_path / "a" / "b" / "c" / "r.txt", "x")
    assert p.read_text() == "x"


# ---------------------------------------------------------------- io: what a rerun clears

def test_a_sweep_rerun_clears_every_file_an_earlier_sweep_wrote(tmp_path):
    """Every file a sweep writes (write_files + write_plots, two controllers: the
    paired figure too) is one that clear_outputs removes; else a rerun with one controller
    (or --no-plots, or --overwrite) keeps the earlier sweep's paired_rms_e1_late.png."""
    from test_sweep_summary import synthetic_result

    from hydrojax import sweep_plots as sp
    from hydrojax import sweep_summary as ss
    res, manifest = synthetic_result(tmp_path)
    ss.write_files(res, manifest, 4)
    written = [p.name for p in sp.write_plots(res, tmp_path)]
    assert "paired_rms_e1_late.png" in written
    (tmp_path / "notes.txt").write_text("the user's")
    io.clear_outputs(tmp_path, "sweep")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]
    # a folder whose name matches a result's pattern is the user's: left, not unlinked (an error)
    (tmp_path / "sensitivity_mine.png").mkdir()
    (tmp_path / "summary.md").mkdir()
    assert io.clear_outputs(tmp_path, "sweep") == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt", "sensitivity_mine.png", "summary.md"]


def test_a_fresh_tune_run_clears_the_earlier_report(tmp_path):
    """A fresh `hydrojax tune` into its own folder clears the earlier run's files
    first (tuning.run: clear_outputs(out, "tune")); report.md, written last, must go too,
    else an interrupted new run leaves the old report describing files that are no longer it."""
    for f in io.OUTPUT_FILES["tune"]:
        (tmp_path / f).write_text("earlier run")
    (tmp_path / "report.md").write_text("earlier run")
    io.clear_outputs(tmp_path, "tune")
    assert list(tmp_path.iterdir()) == []


def test_a_folder_that_cannot_be_entered_is_refused(tmp_path, monkeypatch):
    """A folder with write but no search (x) permission: nothing can be created in
    it, so it is refused before any work (as a user, not root, sees permissions)."""
    _owner_bits_access(monkeypatch)
    d = tmp_path / "noexec"
    d.mkdir()
    d.chmod(0o600)
    try:
        with pytest.raises(hj.ConfigError, match=r"--out .*noexec.* is not writable"):
            io.check_out_dir(d / "new")
    finally:
        d.chmod(0o700)


# ---------------------------------------------------------------- io: reproducible npz bytes

def test_npz_bytes_do_not_depend_on_when_they_are_written(monkeypatch):
    """A resumed sweep's blocks (and a repeated run's results) must be byte-identical to an
    uninterrupted one's, though written at another time (no clock in the zip's entries)."""
    arrays = {"x": np.arange(5.0)}
    a = io.npz_bytes(arrays)
    later = time.localtime(time.time() + 86400 * 400)
    monkeypatch.setattr(time, "localtime", lambda *args: later)
    monkeypatch.setattr(time, "time", lambda: 1e10)
    assert io.npz_bytes(arrays) == a


def test_npz_bytes_do_not_depend_on_the_order_of_the_names():
    """npz_bytes promises bytes that depend only on the arrays (sorted names)."""
    x, y = np.arange(3), np.ones(2)
    assert io.npz_bytes({"a": x, "b": y}) == io.npz_bytes({"b": y, "a": x})


# ---------------------------------------------------------------- io: what a refused resume names

def test_changed_settings_name_a_key_missing_on_either_side_and_count_past_the_limit():
    assert io.changed_settings({"a": "1", "b": "2", "k": "0"}, {"b": "3", "c": "4", "k": "0"}) == (
        "a: stored 1, now (none); b: stored 2, now 3; c: stored (none), now 4")
    before, now = {f"k{i}": "0" for i in range(6)}, {f"k{i}": "1" for i in range(6)}
    assert io.changed_settings(before, now, limit=2) == "k0: stored 0, now 1; k1: stored 0, now 1 (and 4 more)"
    assert io.changed_settings(before, now, limit=6).count(": stored ") == 6 and "more" not in io.changed_settings(
        before, now, limit=6)
    assert io.changed_settings(before, dict(before)) == ""


def test_an_object_array_is_refused_by_name_and_nothing_is_written(tmp_path):
    with pytest.raises(TypeError, match="^reasons: object arrays are not stored$"):
        io.save_npz(tmp_path / "r.npz", x=np.arange(2), reasons=np.array(["ok", None], dtype=object))
    assert list(tmp_path.iterdir()) == []
    # nor read back: an npz holding one (written by other means) is refused, not unpickled
    np.savez(tmp_path / "o.npz", reasons=np.array(["ok", None], dtype=object))
    with pytest.raises(ValueError, match="allow_pickle"):
        io.load_npz(tmp_path / "o.npz")


def test_npz_entries_are_deflated_ordinary_files_that_numpy_reads_back(tmp_path):
    """npz_bytes' zip: each array one deflated .npy entry (a sweep's NaN-heavy columns shrink),
    mode 0644 when unzipped, the fixed 1980 date, in name order."""
    arrays = {"b": np.zeros(10_000), "a": np.arange(3)}
    data = io.npz_bytes(arrays)
    assert len(data) < 10_000  # 80 kB of zeros, deflated
    with zipfile.ZipFile(_stdio.BytesIO(data)) as zf:
        infos = zf.infolist()
    assert [i.filename for i in infos] == ["a.npy", "b.npy"]
    for i in infos:
        assert (i.compress_type, i.external_attr >> 16, i.date_time) == (zipfile.ZIP_DEFLATED, 0o644,
                                                                         (1980, 1, 1, 0, 0, 0)), i.filename
    back = io.load_npz(io.save_npz(tmp_path / "z.npz", **arrays))
    np.testing.assert_array_equal(back["b"], arrays["b"])
    np.testing.assert_array_equal(back["a"], arrays["a"])


def test_a_comparison_inside_a_comparison_is_refused(tmp_path):
    """A comparison written inside another's folder would be taken for one of its runs (metrics.json
    beside config.toml): the outer one's rerun would clear its metrics.json and config.toml and
    leave the rest half deleted. It is refused, as a run there is."""
    outer = tmp_path / "cmp"
    _touch(outer, "metrics.md", "metrics.json", "config.toml", "C1/trajectory.npz", "C1/metrics.json",
           "C1/config.toml")
    with pytest.raises(hj.ConfigError, match=r"^--out .*cmp/nested is inside .*cmp, which holds the results of "
                                             r"`hydrojax compare`; `hydrojax compare` would be taken for one of its "
                                             r"runs: choose another folder$"):
        io.check_out_dir(outer / "nested", command="compare")
    assert not (outer / "nested").exists()
