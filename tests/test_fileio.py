"""Atomic writes: the old file or the complete new one, with ordinary permissions."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from stigmax import fileio


def test_writes_replace_and_create_parents(tmp_path: Path) -> None:
    target = tmp_path / "a" / "b" / "out.json"
    fileio.atomic_write_text(target, "first")
    assert target.read_text() == "first"
    fileio.atomic_write_bytes(target, b"second")
    assert target.read_bytes() == b"second"
    assert [p.name for p in target.parent.iterdir()] == ["out.json"]  # no temp file left


def test_new_files_get_the_umask_mode_and_old_files_keep_theirs(tmp_path: Path) -> None:
    old = os.umask(0o027)
    try:
        fresh = tmp_path / "fresh.txt"
        fileio.atomic_write_text(fresh, "x")
        assert stat.S_IMODE(fresh.stat().st_mode) == 0o640  # 0o666 & ~0o027, not mkstemp's 0o600
    finally:
        os.umask(old)
    kept = tmp_path / "kept.sh"
    kept.write_text("old")
    kept.chmod(0o755)
    fileio.atomic_write_text(kept, "new")
    assert stat.S_IMODE(kept.stat().st_mode) == 0o755 and kept.read_text() == "new"


def test_a_failed_write_leaves_the_old_file_and_no_temp(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    target = tmp_path / "table.csv"
    target.write_text("old")

    def disk_full(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(fileio.os, "fsync", disk_full)
    with pytest.raises(OSError, match="No space"):
        fileio.atomic_write_text(target, "new")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["table.csv"]
