import os

import numpy as np
import pytest

from acob.atomic import atomic_open, atomic_write, fsync_dir


def test_atomic_write_replaces_and_leaves_no_temp(tmp_path):
    path = str(tmp_path / "f.json")
    atomic_write(path, "old")
    atomic_write(path, "new")
    with open(path) as f:
        assert f.read() == "new"
    atomic_write(path, b"\x00bytes")
    with open(path, "rb") as f:
        assert f.read() == b"\x00bytes"
    assert os.listdir(tmp_path) == ["f.json"]


def test_failure_while_writing_keeps_old_file_and_removes_temp(tmp_path):
    path = str(tmp_path / "ep.npz")
    with atomic_open(path, "wb") as f:
        np.savez(f, x=np.arange(3))
    with pytest.raises(RuntimeError):
        with atomic_open(path, "wb", tmp_name=".tmp_ep.npz") as f:
            f.write(b"partial")
            assert os.path.exists(tmp_path / ".tmp_ep.npz")  # the named temp, beside the target
            raise RuntimeError("crash mid-write")
    with np.load(path) as z:
        np.testing.assert_array_equal(z["x"], np.arange(3))
    assert os.listdir(tmp_path) == ["ep.npz"]


def test_failed_rename_removes_temp(tmp_path, monkeypatch):
    path = str(tmp_path / "LATEST")

    def fail(src, dst):
        raise OSError("rename failed")

    monkeypatch.setattr(os, "replace", fail)
    with pytest.raises(OSError):
        atomic_write(path, "3")
    assert os.listdir(tmp_path) == []


def test_atomic_open_text_options_and_modes(tmp_path):
    path = str(tmp_path / "rows.csv")
    with atomic_open(path, "w", newline="") as f:
        f.write("a\r\nb\r\n")
    with open(path, "rb") as f:
        assert f.read() == b"a\r\nb\r\n"
    with pytest.raises(ValueError):
        with atomic_open(path, "a"):
            pass
    fsync_dir(str(tmp_path))
