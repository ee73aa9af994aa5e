"""A safe reader of ``.npz`` archives (numpy's zip of ``.npy`` members) from untrusted files.

``numpy.load`` trusts the file: a member whose header declares 10^14 elements allocates
them (``MemoryError``), a 300 kB archive that inflates to gigabytes is inflated before any
check, and unknown members are silently kept. :func:`read_npz` checks everything it can
*before* reading array data:

1. the zip directory: only the expected members, each once, no encryption;
2. each member's declared uncompressed size (``ZipInfo.file_size``) against its own limit
   (``MemberSpec.max_bytes``; a string member: ``MAX_TEXT_MEMBER_BYTES`` unless it says
   otherwise) and, summed, against ``max_bytes``;
3. each ``.npy`` header (read from the member stream, nothing else is decompressed):
   version 1.0 or 2.0, header at most 10 000 bytes, no object dtype (no pickles), no
   structured or sub-array dtype, dtype kind / item size / rank as the
   :class:`MemberSpec` allows, and header + data size equal to the declared size;

and then reads each array with a hard cap: exactly the bytes its header declares are
decompressed into a preallocated array, and a stream that yields one byte more (or less,
or fails its CRC) is an error.

Two steps, so that the caller can check shapes across members before any data is read:

>>> from mhems.npz import MemberSpec, read_npz_arrays, read_npz_headers
>>> spec = {"x": MemberSpec("f", (8,), (1,)), "n": MemberSpec("u", (1,), (0,))}
>>> headers = read_npz_headers("a.npz", spec, max_bytes=1 << 20, where="a.npz")  # doctest: +SKIP
>>> headers["x"].shape                                                            # doctest: +SKIP
(100,)
>>> arrays = read_npz_arrays("a.npz", headers, where="a.npz")                     # doctest: +SKIP

or in one call, :func:`read_npz`. Errors are :class:`mhems.errors.FileFormatError` (pass
``error=`` to get another :class:`~mhems.errors.MhemsError` subclass, e.g. ``PolicyError``),
naming ``where`` and the member.
"""

from __future__ import annotations

import io
import lzma
import os
import struct
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
from numpy.lib import format as npy_format

from mhems.errors import FileFormatError, MhemsError, short_repr
from mhems.textfiles import open_input

__all__ = ["MAX_HEADER_BYTES", "MAX_TEXT_MEMBER_BYTES", "MemberHeader", "MemberSpec", "read_file_bounded",
           "read_member_bounded", "read_npz", "read_npz_arrays", "read_npz_headers"]

#: Largest ``.npy`` header accepted (numpy's own limit for untrusted files).
MAX_HEADER_BYTES = 10_000
#: Largest string member (a JSON metadata text) a ``MemberSpec`` without its own
#: ``max_bytes`` accepts [bytes, as declared uncompressed]: a metadata text of a few kB
#: that declares 1 GB is a bomb (a 1.2 MB one inflated to 3.1 GB as a str and its JSON).
MAX_TEXT_MEMBER_BYTES = 4 << 20
_COMPRESSIONS = {zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA}
# what zipfile and the decompressors raise on damaged data
_ZIP_ERRORS = (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, zlib.error, lzma.LZMAError,
               ValueError, NotImplementedError, struct.error, RuntimeError)
Source = str | os.PathLike[str] | bytes | bytearray | memoryview | IO[bytes]


@dataclass(frozen=True)
class MemberSpec:
    """What one member may hold.

    Parameters
    ----------
    kinds
        Allowed numpy dtype kinds, e.g. ``"u"`` (unsigned), ``"f"`` (float), ``"U"``
        (unicode string), ``"iu"`` (any integer). Object (``"O"``) and structured
        (``"V"``) dtypes are refused whatever this says.
    itemsizes
        Allowed item sizes in bytes (``(8,)`` for float64); None allows any (strings).
    ndims
        Allowed numbers of axes (``(0,)`` a scalar, ``(3, 4)`` either).
    max_bytes
        Most bytes the member may declare uncompressed (header and data); None: only the
        archive's ``max_bytes`` (or, for a string member, ``MAX_TEXT_MEMBER_BYTES``).
    """

    kinds: str
    itemsizes: tuple[int, ...] | None = None
    ndims: tuple[int, ...] = (1,)
    max_bytes: int | None = None

    def limit_bytes(self) -> int | None:
        """The member's own size limit (None: none beyond the archive's)."""
        if self.max_bytes is not None:
            return self.max_bytes
        return MAX_TEXT_MEMBER_BYTES if set(self.kinds) & set("US") else None


@dataclass(frozen=True)
class MemberHeader:
    """The checked ``.npy`` header of one member (no data read yet)."""

    name: str  # member name without ".npy"
    dtype: np.dtype
    shape: tuple[int, ...]
    fortran_order: bool
    nbytes: int  # bytes of array data
    header_bytes: int  # bytes before the data (magic + header)
    file_size: int  # declared uncompressed size of the member
    compress_size: int  # its compressed size in the archive


def _open_zip(source: Source, where: str, error: type[MhemsError]) -> zipfile.ZipFile:
    if isinstance(source, (bytes, bytearray, memoryview)):
        fp: Any = io.BytesIO(bytes(source))
    elif isinstance(source, (str, os.PathLike)):
        path = Path(source)
        if not path.exists():
            raise error(f"{where}: no such file")
        if path.is_dir():
            raise error(f"{where}: is a directory, expected an .npz file")
        fp = path
    else:
        fp = source
    try:
        return zipfile.ZipFile(fp)
    except _ZIP_ERRORS as exc:
        raise error(f"{where}: not a readable .npz archive ({type(exc).__name__}: {str(exc)[:200]})") from None


def _members(zf: zipfile.ZipFile, names: set[str], where: str,
             error: type[MhemsError]) -> dict[str, zipfile.ZipInfo]:
    infos: dict[str, zipfile.ZipInfo] = {}
    for info in zf.infolist():
        fname = info.filename
        name = fname[:-4] if fname.endswith(".npy") else None
        if name is None or name not in names:
            raise error(f"{where}: unexpected member {short_repr(fname, 60)} (expected "
                        f"{', '.join(sorted(n + '.npy' for n in names))})")
        if name in infos:
            raise error(f"{where}: member {fname} appears twice")
        if info.flag_bits & 0x1:
            raise error(f"{where}: member {fname} is encrypted")
        if info.compress_type not in _COMPRESSIONS:
            raise error(f"{where}: member {fname} uses an unsupported compression ({info.compress_type})")
        infos[name] = info
    missing = sorted(names - set(infos))
    if missing:
        raise error(f"{where}: member {missing[0]}.npy missing")
    return infos


def _read_exact(f: IO[bytes], n: int) -> bytes:
    out = bytearray()
    while len(out) < n:
        block = f.read(n - len(out))
        if not block:
            break
        out += block
    return bytes(out)


def _parse_header(f: IO[bytes], info: zipfile.ZipInfo, name: str, spec: MemberSpec, where: str,
                  error: type[MhemsError]) -> MemberHeader:
    member = f"{where}: member {info.filename}"
    magic = _read_exact(f, 8)
    if len(magic) < 8 or magic[:6] != npy_format.MAGIC_PREFIX:
        raise error(f"{member}: not a .npy array (bad magic)")
    version = (magic[6], magic[7])
    if version not in ((1, 0), (2, 0)):
        raise error(f"{member}: unsupported .npy format version {version[0]}.{version[1]}")
    len_fmt = "<H" if version == (1, 0) else "<I"
    raw_len = _read_exact(f, struct.calcsize(len_fmt))
    if len(raw_len) < struct.calcsize(len_fmt):
        raise error(f"{member}: .npy header cut off")
    (hlen,) = struct.unpack(len_fmt, raw_len)
    if hlen > MAX_HEADER_BYTES:
        raise error(f"{member}: .npy header of {hlen} bytes (more than {MAX_HEADER_BYTES}); refused")
    text = _read_exact(f, hlen)
    if len(text) < hlen:
        raise error(f"{member}: .npy header cut off")
    reader = npy_format.read_array_header_1_0 if version == (1, 0) else npy_format.read_array_header_2_0
    try:
        shape, fortran_order, dtype = reader(io.BytesIO(raw_len + text), max_header_size=MAX_HEADER_BYTES)
    except (ValueError, TypeError, SyntaxError, MemoryError, RecursionError) as exc:
        raise error(f"{member}: bad .npy header ({type(exc).__name__}: {str(exc)[:160]})") from None
    if dtype.hasobject:
        raise error(f"{member}: object arrays (pickled data) are not allowed")
    if dtype.fields is not None or dtype.subdtype is not None or dtype.kind == "V":
        raise error(f"{member}: structured or sub-array dtype {short_repr(str(dtype), 60)} is not allowed")
    if dtype.kind not in spec.kinds:
        raise error(f"{member}: dtype {dtype} is not allowed (kinds {spec.kinds!r})")
    if spec.itemsizes is not None and dtype.itemsize not in spec.itemsizes:
        raise error(f"{member}: dtype {dtype} has item size {dtype.itemsize}; allowed {list(spec.itemsizes)}")
    if len(shape) not in spec.ndims:
        raise error(f"{member}: {len(shape)} axes (shape {short_repr(shape, 60)}); allowed {list(spec.ndims)}")
    if any(d < 0 for d in shape):
        raise error(f"{member}: negative dimension in shape {short_repr(shape, 60)}")
    count = 1
    for d in shape:  # Python ints: no overflow
        count *= d
    nbytes = count * dtype.itemsize
    header_bytes = 8 + len(raw_len) + hlen
    if header_bytes + nbytes != info.file_size:
        raise error(f"{member}: header declares {nbytes} data bytes (shape {short_repr(shape, 60)}, {dtype}), "
                    f"but the member holds {info.file_size - header_bytes}")
    return MemberHeader(name, dtype, tuple(shape), bool(fortran_order), nbytes, header_bytes,
                        info.file_size, info.compress_size)


def read_member_bounded(zf: zipfile.ZipFile, info: zipfile.ZipInfo, max_bytes: int) -> bytes | None:
    """The bytes of one zip member, or None when it declares more than ``max_bytes``.

    Never ``zf.read(info)``: zipfile inflates a whole compressed block in one call, up to
    2 GiB, before it cuts the result to the declared size, so a member that declares 2 kB
    and inflates to 1 GiB costs 1 GiB. ``read(n)`` inflates at most ``n`` bytes per call.
    Errors (a bad CRC, damaged data) are zipfile's and zlib's.
    """
    if info.file_size > max_bytes:
        return None
    with zf.open(info) as f:
        data = _read_exact(f, info.file_size)
        f.read(1)  # at the declared end: zipfile checks the CRC here
    return data


def read_file_bounded(path: str | os.PathLike, *, max_bytes: int, what: str, error: type[MhemsError],
                      limit_hint: str = "") -> bytes:
    """The bytes of the ``what`` file ``path`` (e.g. "policy file"), refused before reading
    when larger than ``max_bytes``; ``error`` names the file for a missing, oversized,
    directory or unreadable one (``limit_hint`` follows the limit, e.g. its variable)."""
    where = str(path)
    try:
        with open_input(path) as f:
            size = os.fstat(f.fileno()).st_size
            if size > max_bytes:
                raise error(f"{where}: {size} bytes is more than a {what} may hold ({max_bytes}{limit_hint})")
            return f.read()
    except FileNotFoundError:
        raise error(f"{where}: no such {what}") from None
    except IsADirectoryError:
        raise error(f"{where}: is a directory, not a {what}") from None
    except OSError as exc:
        raise error(f"{where}: cannot read {what}: {exc}") from None


def read_npz_headers(source: Source, members: Mapping[str, MemberSpec], *, max_bytes: int, where: str,
                     error: type[MhemsError] = FileFormatError) -> dict[str, MemberHeader]:
    """Check an ``.npz`` archive and the headers of its members; no array data is read.

    Parameters
    ----------
    source
        A path, the archive's bytes, or a seekable binary file.
    members
        Member name (without ``.npy``) -> what it may hold. Every member must be present,
        once; any other member is an error.
    max_bytes
        Most bytes the arrays may hold in total (declared sizes and headers alike).
    where
        What to name in messages (the file path).
    error
        The exception class to raise (default :class:`~mhems.errors.FileFormatError`).

    Returns
    -------
    dict
        Member name -> :class:`MemberHeader`.

    Raises
    ------
    error
        ``"<where>: member <name>.npy: <problem>"`` or ``"<where>: <problem>"``.
    """
    headers: dict[str, MemberHeader] = {}
    with _open_zip(source, where, error) as zf:
        infos = _members(zf, set(members), where, error)
        total = 0
        for name, info in infos.items():
            own = members[name].limit_bytes()
            if own is not None and info.file_size > own:  # before anything is inflated
                raise error(f"{where}: member {info.filename} declares {info.file_size} bytes uncompressed; "
                            f"it may hold at most {own} bytes")
            total += info.file_size
            if info.file_size > max_bytes or total > max_bytes:
                raise error(f"{where}: member {info.filename} declares {info.file_size} bytes uncompressed; "
                            f"the members may hold {max_bytes} bytes in all")
        for name, info in infos.items():
            try:
                with zf.open(info) as f:
                    headers[name] = _parse_header(f, info, name, members[name], where, error)
            except MhemsError:
                raise
            except _ZIP_ERRORS as exc:
                raise error(f"{where}: member {info.filename}: corrupt ({type(exc).__name__}: "
                            f"{str(exc)[:160]})") from None
    total = sum(h.nbytes for h in headers.values())
    if total > max_bytes:
        raise error(f"{where}: the arrays hold {total} bytes; at most {max_bytes} are allowed")
    return headers


def read_npz_arrays(source: Source, headers: Mapping[str, MemberHeader], *, where: str,
                    error: type[MhemsError] = FileFormatError) -> dict[str, np.ndarray]:
    """Read the arrays whose headers :func:`read_npz_headers` returned.

    Each member is read into a preallocated array of the size its header declares; the
    stream must end exactly there and pass the zip CRC. The header is read again and
    must be the same (the file may have changed in between).

    Raises
    ------
    error
        Naming ``where`` and the member: a stream that yields more or fewer bytes than
        declared, a CRC or decompression error, a header that changed.
    """
    out: dict[str, np.ndarray] = {}
    with _open_zip(source, where, error) as zf:
        for name, h in headers.items():
            fname = f"{name}.npy"
            try:
                info = zf.getinfo(fname)
            except KeyError:
                raise error(f"{where}: member {fname} missing") from None
            spec = MemberSpec(h.dtype.kind, (h.dtype.itemsize,), (len(h.shape),))
            try:
                with zf.open(info) as f:
                    again = _parse_header(f, info, name, spec, where, error)
                    if (again.dtype, again.shape, again.fortran_order) != (h.dtype, h.shape, h.fortran_order):
                        raise error(f"{where}: member {fname} changed since its header was read")
                    shape = h.shape[::-1] if h.fortran_order else h.shape
                    array = np.empty(shape, dtype=h.dtype)
                    view = memoryview(array.reshape(-1).view(np.uint8)) if h.nbytes else memoryview(b"")
                    got = 0
                    while got < h.nbytes:
                        n = f.readinto(view[got:])
                        if not n:
                            break
                        got += n
                    if got < h.nbytes:
                        raise error(f"{where}: member {fname}: data ends after {got} of {h.nbytes} bytes")
                    if f.read(1):  # also makes zipfile check the CRC at the end
                        raise error(f"{where}: member {fname} holds more data than its header declares")
            except MhemsError:
                raise
            except _ZIP_ERRORS as exc:
                raise error(f"{where}: member {fname}: corrupt ({type(exc).__name__}: {str(exc)[:160]})") from None
            out[name] = array.T if h.fortran_order else array
    return out


def read_npz(source: Source, members: Mapping[str, MemberSpec], *, max_bytes: int, where: str,
             error: type[MhemsError] = FileFormatError) -> dict[str, np.ndarray]:
    """:func:`read_npz_headers` then :func:`read_npz_arrays`: the checked arrays.

    Raises
    ------
    error
        See the two functions.
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        source = bytes(source)
    elif not isinstance(source, (str, os.PathLike)):
        source = source.read()  # one read: both steps then see the same bytes
    headers = read_npz_headers(source, members, max_bytes=max_bytes, where=where, error=error)
    return read_npz_arrays(source, headers, where=where, error=error)
