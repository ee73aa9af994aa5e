"""One rule for every output flag (``--out``, ``--record``, ``--csv``, ``--trace``, ``--plot``,
``--log-dir``): nothing a user owns is ever overwritten.

:func:`check_output` is called by each command on each of its output paths *before* any
work starts (before a solve runs or a node starts). It refuses, with an
:class:`~mhems.errors.OutputError` naming the flag, the path and the reason:

1. the path is one of the command's inputs (the same resolved path, or the same file by
   ``(st_dev, st_ino)``, so a hard link or a symlink to an input is caught too); ``force``
   does not lift this;
2. the path is a symbolic link (a link is never followed for writing; with ``force`` the
   link itself is replaced by the new file, its target is left alone), or one of its parent
   folders is a symbolic link pointing outside the folder that holds it (``/tmp ->
   /private/tmp`` stays fine, ``out -> /etc`` does not);
3. an existing file is not of the kind the command writes, unless ``force`` is given
   (:data:`KINDS`, each with a cheap test of the file's first bytes, below);
4. the parent folder cannot be created or written (``/proc/nope/p.npz``), or the path is a
   folder where a file is wanted, or a file where a folder is wanted.

What counts as "of the kind" (read at most a few kB, never a whole file):

========== ================================================================================
kind       an existing file is replaced when
========== ================================================================================
policy     a zip whose directory holds ``metadata.npy`` and ``control_map.npy`` (mhems solve)
strategy   a zip holding ``metadata.npy`` and exactly the members of one strategy kind of
           :data:`mhems.strategy_file.ARRAYS` (mhems train)
bag        it starts with the MCAP magic ``\\x89MCAP0\\r\\n`` (or is empty: an aborted record)
csv        its first line equals ``header`` (or starts with ``header`` + ``","``: a topic's
           columns after fixed ones); without ``header``: it is a header of 2 or more
           lowercase names (``[a-z][a-z0-9_.]*``), the style of every CSV mhems writes
json       its first non-blank byte is ``{`` or ``[``
png        it starts with the PNG signature (``\\x89PNG``)
yaml       its first line starts with ``marker`` (default ``"# mhems"``: the comment every
           YAML mhems writes opens with)
md         its first line starts with ``marker`` when one is given (default: any text file)
dir        it is a folder that is empty or holds only names matching ``members`` (glob
           patterns; hidden temporary files ``.*.tmp`` and the command's own inputs are
           always allowed); without ``members`` any folder is accepted
========== ================================================================================

The writing itself stays atomic (:mod:`mhems.atomic`): a refused or failed run leaves every
file as it was.

>>> from mhems.outputs import check_output
>>> out = check_output("p.npz", kind="policy", inputs=["cycles/nedc.csv"])  # doctest: +SKIP
"""

from __future__ import annotations

import fnmatch
import os
import re
import stat
import zipfile
from collections.abc import Iterable
from pathlib import Path

from mhems.errors import OutputError

__all__ = ["KINDS", "add_force_argument", "check_output", "check_outputs", "plant_inputs", "same_file"]

#: The kinds of output :func:`check_output` knows (see the module docstring for each test).
KINDS = ("policy", "strategy", "bag", "csv", "json", "png", "yaml", "md", "dir")

_MCAP_MAGIC = b"\x89MCAP0\r\n"
_PNG_MAGIC = b"\x89PNG"  # the signature's first 4 bytes: enough to tell a PNG from other files
_ZIP_MAGIC = b"PK\x03\x04"
_HEAD_BYTES = 4096  # how much of an existing file the kind tests read at most
_CSV_NAME = re.compile(r"[a-z][a-z0-9_.]*\Z")
_ALWAYS_IN_DIR = (".*.tmp", ".*.tmp-*")  # temporary files of mhems.atomic and older writers


def _lstat(path: Path) -> os.stat_result | None:
    try:
        return os.lstat(path)
    except FileNotFoundError:
        return None
    except OSError as exc:  # ENOTDIR (a parent is a file), EACCES, ELOOP, ENAMETOOLONG
        raise OutputError(f"cannot inspect {path}: {exc.strerror or exc}") from None


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """True if ``a`` and ``b`` name the same file: the same resolved path, or both exist and
    have the same ``(st_dev, st_ino)`` (a hard link, a symlink, a bind mount)."""
    try:
        if os.path.realpath(a) == os.path.realpath(b):
            return True
        sa, sb = os.stat(a), os.stat(b)
    except (OSError, ValueError):
        return False
    return (sa.st_dev, sa.st_ino) == (sb.st_dev, sb.st_ino)


def _head(path: Path, n: int = _HEAD_BYTES) -> bytes:
    try:
        with open(path, "rb") as f:
            return f.read(n)
    except OSError:
        return b""


def _first_line(path: Path) -> str | None:
    data = _head(path)
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return None
    return text.splitlines()[0] if text else ""


def _zip_names(path: Path) -> set[str] | None:
    # the central directory only: zipfile reads the end record and the directory, no member data
    if _head(path, 4) != _ZIP_MAGIC:
        return None
    try:
        with zipfile.ZipFile(path) as zf:
            return set(zf.namelist())
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        return None


def _is_kind(path: Path, kind: str, header: str | None, marker: str | None) -> bool:
    """Whether the existing regular file ``path`` is of ``kind`` (the cheap tests of the
    module docstring)."""
    if kind == "policy":
        names = _zip_names(path)
        return names is not None and {"metadata.npy", "control_map.npy"} <= names
    if kind == "strategy":
        from mhems.strategy_file import ARRAYS

        names = _zip_names(path)
        return names is not None and any(names == {"metadata.npy", *(f"{m}.npy" for m in spec)}
                                         for spec in ARRAYS.values())
    if kind == "bag":
        head = _head(path, len(_MCAP_MAGIC))
        return head == _MCAP_MAGIC or head == b""
    if kind == "png":
        return _head(path, len(_PNG_MAGIC)) == _PNG_MAGIC
    if kind == "json":
        return _head(path).lstrip()[:1] in (b"{", b"[")
    line = _first_line(path)
    if line is None:  # not UTF-8 text
        return False
    if kind == "csv":
        if header is not None:
            return line == header or line.startswith(header + ",")
        names = line.strip().split(",")
        return len(names) >= 2 and all(_CSV_NAME.match(n) for n in names)
    if kind == "yaml":
        return line.startswith(marker or "# mhems")
    if kind == "md":
        return marker is None or line.startswith(marker)
    raise ValueError(f"check_output: unknown kind {kind!r} (known: {', '.join(KINDS)})")  # programming error


def _check_parents(path: Path, what: str) -> None:
    """Refuse a parent folder that is a symlink pointing outside the folder holding it, or a
    parent that exists and is not a folder."""
    absolute = Path(os.path.abspath(path))
    for parent in reversed(absolute.parents):
        st = _lstat(parent)
        if st is None:
            return  # the rest does not exist yet: it will be created
        if stat.S_ISLNK(st.st_mode):
            holder = os.path.realpath(parent.parent)
            target = os.path.realpath(parent)
            if os.path.commonpath([holder, target]) != holder:
                raise OutputError(f"{what} {path}: the folder {parent} is a symbolic link to {target}, outside "
                                  f"{holder}: an output is never written through a link")
            st = os.stat(parent)
        if not stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{what} {path}: cannot write: {parent} is not a folder")


def _make_parent(folder: Path, what: str, path: Path) -> None:
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{what} {path}: cannot create the folder {folder}: {exc.strerror or exc}") from None
    if not os.access(folder, os.W_OK | os.X_OK):
        raise OutputError(f"{what} {path}: the folder {folder} is not writable")


def check_output(path: str | os.PathLike[str], *, kind: str, inputs: Iterable[str | os.PathLike[str] | None] = (),
                 force: bool = False, what: str = "--out", header: str | None = None, marker: str | None = None,
                 members: Iterable[str] | None = None) -> Path:
    """Check that a command may write ``path``; create its missing parent folders.

    Parameters
    ----------
    path
        The output file (or folder, for ``kind="dir"``).
    kind
        What the command writes: one of :data:`KINDS`.
    inputs
        Every file the command reads (cycle CSVs, policy and strategy files, parameter YAMLs,
        bags); ``None`` entries and names that are not files are ignored.
    force
        Replace an existing file of another kind (``--force``). Never lifts the input rule.
    what
        The flag, for messages (``"--out"``, ``"--record"``).
    header
        For ``kind="csv"``: the header line the command writes (or its fixed first columns).
    marker
        For ``kind="yaml"`` / ``"md"``: the text the file's first line starts with.
    members
        For ``kind="dir"``: glob patterns of the names the command writes into the folder.

    Returns
    -------
    Path
        ``path`` as a :class:`~pathlib.Path`.

    Raises
    ------
    OutputError
        If the path is an input, a symbolic link, an existing file of another kind (without
        ``force``), or its folder cannot be created or written.
    """
    if kind not in KINDS:
        raise ValueError(f"check_output: unknown kind {kind!r} (known: {', '.join(KINDS)})")  # programming error
    raw = os.fspath(path)
    if not raw or "\x00" in raw:
        raise OutputError(f"{what}: not a usable file name: {raw!r}")
    path = Path(raw)
    inputs = [inp for inp in inputs if inp is not None]
    for inp in inputs:
        if same_file(path, inp):
            raise OutputError(f"{what} {path}: is the input {inp}; write the output to another file")
    _check_parents(path, what)
    st = _lstat(path)
    if st is not None and stat.S_ISLNK(st.st_mode):
        if not force:
            raise OutputError(f"{what} {path}: is a symbolic link (to {os.readlink(path)}); an output is never "
                              f"written through a link (--force replaces the link itself)")
        st = None  # the atomic writer replaces the link, not its target
    if kind == "dir":
        if st is not None:
            if not stat.S_ISDIR(st.st_mode):
                raise OutputError(f"{what} {path}: is an existing file, not a folder")
            if members is not None and not force:
                patterns = (*members, *_ALWAYS_IN_DIR)
                try:
                    # the command's own inputs may sit in its output folder (it never writes them)
                    foreign = sorted(n for n in os.listdir(path) if not any(fnmatch.fnmatch(n, p) for p in patterns)
                                     and not any(same_file(path / n, inp) for inp in inputs))
                except OSError as exc:
                    raise OutputError(f"{what} {path}: cannot list the folder: {exc.strerror or exc}") from None
                if foreign:
                    shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
                    raise OutputError(f"{what} {path}: the folder holds files this command does not write "
                                      f"({shown}); use an empty folder, or --force")
        _make_parent(path, what, path)
        return path
    if st is not None:
        if stat.S_ISDIR(st.st_mode):
            raise OutputError(f"{what} {path}: is a directory, expected a file name")
        if not stat.S_ISREG(st.st_mode):
            raise OutputError(f"{what} {path}: is not a regular file")
        if not force and not _is_kind(path, kind, header, marker):
            raise OutputError(f"{what} {path}: exists and is not a {kind} file this command writes; "
                              f"not replaced (--force replaces it)")
    _make_parent(path.parent if path.parent != Path("") else Path("."), what, path)
    return path


def check_outputs(outputs: Iterable[tuple], *, inputs: Iterable[str | os.PathLike[str] | None] = (),
                  force: bool = False) -> None:
    """:func:`check_output` on each ``(path, kind, what)`` or ``(path, kind, what, options)``
    (``options``: a dict of ``header``, ``marker``, ``members``) whose path is not None, and
    refuse two outputs naming the same file.

    Raises
    ------
    OutputError
        As :func:`check_output`, or if two outputs are the same file.
    """
    inputs = list(inputs)
    seen: list[tuple[str | os.PathLike[str], str]] = []
    for path, kind, what, *options in outputs:
        if path is None:
            continue
        for other, other_what in seen:
            if same_file(path, other):
                raise OutputError(f"{what} {path}: is also {other_what}; give each output its own file")
        check_output(path, kind=kind, inputs=inputs, force=force, what=what, **(options[0] if options else {}))
        seen.append((path, what))


def add_force_argument(parser) -> None:
    """Add ``--force`` (replace an existing output of another kind) to an argparse parser."""
    parser.add_argument("--force", action="store_true",
                        help="replace an existing output file even if it is not of the kind this command writes "
                             "(never one of its inputs, never through a symbolic link)")


def plant_inputs(params: Iterable[str | os.PathLike[str]] | str | os.PathLike[str] | None) -> list[str]:
    """The parameter files a command reads: those given (``--params``) and the default
    ``params/plant.yaml`` (which no output may replace either)."""
    from mhems.params import DEFAULT_PLANT_FILE

    given = [] if params is None else [params] if isinstance(params, (str, os.PathLike)) else list(params)
    return [os.fspath(p) for p in given] + [os.fspath(DEFAULT_PLANT_FILE)]
