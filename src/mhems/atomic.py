"""Write files atomically: to a temporary name in the target's directory, renamed over the
target only once the writing has succeeded.

A failed or interrupted write (bad input found half-way, disk full, an exception, Ctrl-C)
removes the temporary file and leaves whatever was at the target untouched. Readers never
see a half-written file. The file is fsync-ed before the rename, so a crash right after it
does not leave an empty file either.

>>> from mhems.atomic import atomic_open, atomic_path
>>> with atomic_open("out.csv", "w", newline="") as f:      # doctest: +SKIP
...     f.write("a,b\\n")
>>> with atomic_path("fig.png") as tmp:                     # doctest: +SKIP
...     fig.savefig(tmp, format="png")  # the temporary name does not end in .png

Notes
-----
The temporary file is ``.<name>.<random>.tmp`` beside the target (same file system, so
the rename is atomic). A new file gets the permissions ``open()`` would give it (0o666
less the umask); a replaced file keeps its permission bits. A symbolic link at the target
is replaced by the new file, not followed.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Iterator
from pathlib import Path
from typing import IO, Any

__all__ = ["AtomicPath", "atomic_open", "atomic_path", "atomic_write_bytes", "fsync_dir"]


class AtomicPath:
    """A temporary file beside ``path``: :meth:`commit` renames it over ``path``,
    :meth:`discard` removes it. For writers that outlive a ``with`` block (``BagWriter``);
    otherwise use :func:`atomic_path` or :func:`atomic_open`.

    Parameters
    ----------
    path
        The target file. Its directory must exist.
    fsync
        ``os.fsync`` the file before the rename (default True).
    sync_dir
        Also ``os.fsync`` the directory after the rename (default False), so that the new
        name survives a crash (a resumable writer that reports a file as done needs it).

    Raises
    ------
    IsADirectoryError
        If ``path`` is a directory.
    OSError
        If the temporary file cannot be created (directory missing or read-only).
    """

    def __init__(self, path: str | os.PathLike[str], *, fsync: bool = True, sync_dir: bool = False) -> None:
        self.path = Path(path)
        self.fsync = fsync
        self.sync_dir = sync_dir
        if self.path.is_dir():
            raise IsADirectoryError(21, "Is a directory", str(self.path))
        directory = self.path.parent
        for _ in range(100):
            tmp = directory / f".{self.path.name}.{secrets.token_hex(4)}.tmp"
            try:
                # O_EXCL: never reuse someone else's file; mode 0o666 lets the umask apply
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                continue
            os.close(fd)
            self.tmp = tmp
            break
        else:  # pragma: no cover - 100 collisions of 32 random bits
            raise FileExistsError(17, "no free temporary name", str(directory))
        self.done = False

    def commit(self) -> Path:
        """Rename the temporary file over the target; returns the target."""
        if self.done:
            raise RuntimeError(f"{self.path}: already committed or discarded")
        try:
            if self.fsync:
                fd = os.open(self.tmp, os.O_RDONLY)
                try:
                    os.fsync(fd)
                finally:
                    os.close(fd)
            try:
                old = os.lstat(self.path)
            except FileNotFoundError:
                old = None
            if old is not None and stat.S_ISREG(old.st_mode):  # keep a replaced file's mode
                os.chmod(self.tmp, stat.S_IMODE(old.st_mode))
            os.replace(self.tmp, self.path)
        except BaseException:
            self.discard()
            raise
        self.done = True
        if self.sync_dir:
            fsync_dir(self.path.parent)
        return self.path

    def discard(self) -> None:
        """Remove the temporary file (the target is left as it was). Idempotent."""
        self.done = True
        with contextlib.suppress(FileNotFoundError):
            os.unlink(self.tmp)


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """``os.fsync`` a directory (its entries: a rename into it); a file system that cannot
    sync a directory is left as it is."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], *, fsync: bool = True, sync_dir: bool = False) -> Iterator[Path]:
    """Yield a temporary path to write; on a normal exit it is renamed to ``path``, on an
    exception it is removed and ``path`` keeps its old content.

    Raises
    ------
    IsADirectoryError, OSError
        As :class:`AtomicPath`; and what the rename raises.
    """
    target = AtomicPath(path, fsync=fsync, sync_dir=sync_dir)
    try:
        yield target.tmp
    except BaseException:
        target.discard()
        raise
    target.commit()


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", *, fsync: bool = True,
                **kwargs: Any) -> Iterator[IO[Any]]:
    """``open(path, mode, **kwargs)`` on a temporary file renamed to ``path`` on success.

    ``mode`` must be a write mode (``"w"``, ``"wb"``, ``"x"`` is not supported). Text modes
    default to UTF-8 unless ``encoding`` is given.
    """
    if not mode.startswith("w"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    if "b" not in mode:
        kwargs.setdefault("encoding", "utf-8")
    with atomic_path(path, fsync=fsync) as tmp:
        with open(tmp, mode, **kwargs) as f:
            yield f


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, *, fsync: bool = True,
                       sync_dir: bool = False) -> Path:
    """Write ``data`` to ``path`` atomically (:func:`atomic_path`); returns ``path``.

    Raises
    ------
    IsADirectoryError, OSError
        As :func:`atomic_path`.
    """
    path = Path(path)
    with atomic_path(path, fsync=fsync, sync_dir=sync_dir) as tmp:
        tmp.write_bytes(data)
    return path
