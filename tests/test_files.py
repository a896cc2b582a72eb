"""Writing a file whole or not at all (ttnpb.files)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from ttnpb.files import atomic_write, atomic_write_text


def test_a_write_replaces_the_file_and_leaves_nothing_beside_it(tmp_path: Path) -> None:
    path = tmp_path / "record.json"
    path.write_text("old")
    assert atomic_write_text(path, "new\n") == path
    assert path.read_text() == "new\n"
    binary = tmp_path / "data.bin"
    assert atomic_write(binary, lambda handle: handle.write(b"\x00\x01")) == binary
    assert binary.read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.bin", "record.json"]


def test_a_failed_write_keeps_the_old_file_and_removes_its_temporary(tmp_path: Path) -> None:
    path = tmp_path / "model.pt"
    path.write_bytes(b"the old model")

    def half_then_fail(handle) -> None:
        handle.write(b"half a new model")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert path.read_bytes() == b"the old model"
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]
    with pytest.raises(KeyboardInterrupt):  # Ctrl-C while writing: the same
        atomic_write(path, lambda handle: (_ for _ in ()).throw(KeyboardInterrupt()))
    assert [p.name for p in tmp_path.iterdir()] == ["model.pt"]


def test_the_file_is_readable_as_a_plain_open_would_make_it(tmp_path: Path) -> None:
    """tempfile.mkstemp makes a file 0600; a model or record on shared storage must stay readable by the
    cluster's other users, as the umask allows."""
    before = os.umask(0o022)
    try:
        path = atomic_write_text(tmp_path / "shared.json", "{}")
    finally:
        os.umask(before)
    assert stat.S_IMODE(path.stat().st_mode) == 0o644


def test_a_missing_folder_is_an_os_error_and_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        atomic_write_text(tmp_path / "no" / "such" / "folder.json", "{}")
    assert list(tmp_path.iterdir()) == []
