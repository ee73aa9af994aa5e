"""mhems.atomic: a file appears whole or not at all; an old file survives a failed write."""
from __future__ import annotations

import os
import stat
from pathlib import Path

import pytest

from mhems.atomic import AtomicPath, atomic_open, atomic_path


def _leftovers(directory: Path) -> list[str]:
    return sorted(p.name for p in directory.iterdir() if p.name.endswith(".tmp"))


def test_atomic_open_writes_and_renames(tmp_path: Path) -> None:
    out = tmp_path / "a.csv"
    with atomic_open(out, "w", newline="") as f:
        f.write("x,y\n")
        assert not out.exists()  # nothing at the target until the end
    assert out.read_text() == "x,y\n"
    assert _leftovers(tmp_path) == []


def test_exception_keeps_the_old_file_and_removes_the_temporary(tmp_path: Path) -> None:
    out = tmp_path / "a.csv"
    out.write_text("precious\n")
    with pytest.raises(RuntimeError, match="half-way"):
        with atomic_open(out, "w") as f:
            f.write("partial")
            raise RuntimeError("half-way")
    assert out.read_text() == "precious\n"
    assert _leftovers(tmp_path) == []


def test_keyboard_interrupt_too(tmp_path: Path) -> None:
    out = tmp_path / "a.bin"
    out.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt):
        with atomic_path(out) as tmp:
            tmp.write_bytes(b"new")
            raise KeyboardInterrupt
    assert out.read_bytes() == b"old" and _leftovers(tmp_path) == []


def test_mode_of_new_and_replaced_files(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        new = tmp_path / "new.txt"
        with atomic_open(new) as f:
            f.write("n")
        assert stat.S_IMODE(new.stat().st_mode) == 0o644
        old = tmp_path / "old.txt"
        old.write_text("o")
        old.chmod(0o600)
        with atomic_open(old) as f:
            f.write("p")
        assert stat.S_IMODE(old.stat().st_mode) == 0o600 and old.read_text() == "p"
    finally:
        os.umask(umask)


def test_temporary_is_beside_the_target_and_hidden(tmp_path: Path) -> None:
    target = AtomicPath(tmp_path / "fig.png")
    assert target.tmp.parent == tmp_path and target.tmp.name.startswith(".fig.png.")
    target.discard()
    assert not target.tmp.exists() and not (tmp_path / "fig.png").exists()


def test_directory_target_and_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(IsADirectoryError):
        with atomic_path(tmp_path):
            pass
    with pytest.raises(FileNotFoundError):
        with atomic_path(tmp_path / "no_dir" / "x.csv"):
            pass


def test_read_mode_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="mode"):
        with atomic_open(tmp_path / "x", "r"):
            pass
