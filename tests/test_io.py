"""Atomic writes (hydrojax.io): a result is either the old file or the whole new one, never
a half-written one; no temp file is left behind; results are ordinary files (umask);
an output folder that cannot be written is refused naming the option."""
import os
import stat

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
    assert seen["data"] == b"new contents"
    assert _leftovers(tmp_path) == []  # the temp file is removed
    monkeypatch.undo()
    io.save_npz(path.with_name("r.npz"), x=np.arange(3))
    io.atomic_write_text(path, "new contents")
    assert path.read_text() == "new contents" and _leftovers(tmp_path) == []
    np.testing.assert_array_equal(io.load_npz(tmp_path / "r.npz")["x"], np.arange(3))


def test_written_files_are_ordinary_files_under_the_umask(tmp_path):
    old = os.umask(0o022)
    try:
        p = io.atomic_write_text(tmp_path / "a" / "b.txt", "x")  # missing folders are created
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == 0o644  # not mkstemp's 0600


def test_an_out_folder_that_cannot_be_written_is_refused_naming_the_option(tmp_path, monkeypatch):
    # As a user (not root) sees permissions: the owner's bits decide.
    def access(p, mode):
        m = os.stat(p).st_mode
        return all(m & bit for flag, bit in ((os.R_OK, 0o400), (os.W_OK, 0o200), (os.X_OK, 0o100)) if mode & flag)

    monkeypatch.setattr(os, "access", access)
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)  # readable and enterable, not writable
    try:
        with pytest.raises(hj.ConfigError, match=r"--out .*ro/new: .*ro is not writable"):
            io.check_out_dir(ro / "new")
        with pytest.raises(hj.ConfigError, match=r"--where .*ro is not writable"):
            io.check_out_dir(ro, option="--where")
    finally:
        ro.chmod(0o700)
    assert io.check_out_dir(ro / "new") == ro / "new" and not (ro / "new").exists()


@pytest.mark.parametrize("owner,marker", [("simulate", "trajectory.npz"), ("compare", "metrics.md"),
                                          ("sweep", "sweep.json"), ("sweep", "blocks/manifest.json"),
                                          ("tune", "checkpoint.npz"), ("tune", "history.csv")])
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
