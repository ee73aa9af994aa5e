"""mhems.npz: a policy file read like numpy.load, and every kind of bomb or lie refused
before (or while) reading, fast and in little memory."""
from __future__ import annotations

import io
import struct
import time
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from mhems.errors import FileFormatError, PolicyError
from mhems.npz import MemberSpec, read_npz, read_npz_arrays, read_npz_headers
from mhems.policy import Policy, make_metadata

#: The members of a policy file (without cost-to-go), as mhems.policy reads them.
from mhems.policy.format import MEMBER_SPECS as POLICY_MEMBERS  # noqa: E402

MiB = 1 << 20


def _policy(tmp_path: Path, n: int = 5) -> Path:
    md = make_metadata(setting="hybrid-cold", powertrain="hybrid", with_theta=True, cycle="x",
                       cycle_sha256="0" * 64, cycle_n_steps=n, params_sha256="1" * 64, grids={},
                       solver_version="test")
    rng = np.random.default_rng(0)
    pol = Policy(rng.integers(0, 3, (n, 4, 3, 2), dtype=np.uint8), np.array([1, 2, 3], np.uint8),
                 np.array([0.0, 0.5, 0.0]), np.linspace(0.0, 1.5e5, 4), np.array([1, 2, 3], np.uint8),
                 np.array([20.0, 80.0]), md)
    return pol.save(tmp_path / "p.npz")


def _npy_header(dtype: object, shape: tuple[int, ...], fortran: bool = False) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": dtype, "fortran_order": fortran, "shape": shape})
    return buf.getvalue()


def _members_of(path: Path, replace: dict[str, bytes | None] | None = None,
                add: dict[str, bytes] | None = None) -> bytes:
    """The policy archive with some members replaced (None: removed) or added."""
    replace, add = replace or {}, add or {}
    out = io.BytesIO()
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            data = replace.get(info.filename, src.read(info.filename))
            if data is not None:
                dst.writestr(info.filename, data)
        for name, data in add.items():
            dst.writestr(name, data)
    return out.getvalue()


def _zip_raw(members: list[tuple[str, bytes, int, int]]) -> bytes:
    """A zip of already deflated members: (name, raw deflate data, crc32, declared size)."""
    out, central = bytearray(), bytearray()
    for name, data, crc, size in members:
        offset = len(out)
        fname = name.encode()
        out += struct.pack("<4sHHHHHIIIHH", b"PK\x03\x04", 20, 0, 8, 0, 0x21, crc, len(data), size, len(fname), 0)
        out += fname + data
        central += struct.pack("<4sHHHHHHIIIHHHHHII", b"PK\x01\x02", 20, 20, 0, 8, 0, 0x21, crc, len(data), size,
                               len(fname), 0, 0, 0, 0, 0, offset) + fname
    cd_offset = len(out)
    out += central
    out += struct.pack("<4sHHHHIIH", b"PK\x05\x06", 0, 0, len(members), len(members), len(central), cd_offset, 0)
    return bytes(out)


def _deflated_zeros(prefix: bytes, total: int) -> tuple[bytes, int]:
    """A raw deflate stream of ``prefix`` + zeros, ``total`` bytes in all, and its CRC, made
    without ever holding more than 1 MiB: full-flushed 1 MiB blocks of zeros are
    self-contained, so one compressed block is repeated."""
    co = zlib.compressobj(9, zlib.DEFLATED, -15)
    first = co.compress(prefix + bytes(MiB - len(prefix))) + co.flush(zlib.Z_FULL_FLUSH)
    block = co.compress(bytes(MiB)) + co.flush(zlib.Z_FULL_FLUSH)
    tail = co.flush(zlib.Z_FINISH)
    n_blocks = total // MiB - 1
    assert total % MiB == 0 and n_blocks >= 0
    crc = zlib.crc32(prefix + bytes(MiB - len(prefix)))
    zeros = bytes(16 * MiB)
    left = n_blocks * MiB
    while left:
        step = min(left, len(zeros))
        crc = zlib.crc32(zeros[:step], crc)
        left -= step
    return first + block * n_blocks + tail, crc


def _bomb(total: int, declared: int | None = None, shape: tuple[int, ...] | None = None) -> bytes:
    """A control_map member inflating to ``total`` bytes, declaring ``declared``."""
    header = _npy_header("|u1", shape or (total - 128, 1, 1))
    assert len(header) == 128
    data, crc = _deflated_zeros(header, total)
    return _zip_raw([("control_map.npy", data, crc, total if declared is None else declared)])


def _within(seconds: float, mbytes: float, fn) -> None:
    """``fn()`` (which must raise FileFormatError) within the time and memory budget."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        with pytest.raises(FileFormatError) as info:
            fn()
    finally:
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert elapsed < seconds, elapsed
    assert peak < mbytes * MiB, peak / MiB
    return info.value


def test_reads_a_policy_file_like_numpy_load(tmp_path: Path) -> None:
    path = _policy(tmp_path)
    got = read_npz(path, POLICY_MEMBERS, max_bytes=64 * MiB, where=str(path))
    with np.load(path, allow_pickle=False) as want:
        assert set(got) == set(want.files)
        for name in want.files:
            assert got[name].dtype == want[name].dtype and got[name].shape == want[name].shape
            np.testing.assert_array_equal(got[name], want[name])
    assert str(got["metadata"][()]).startswith("{")
    # bytes and a file object do as well as a path
    data = path.read_bytes()
    for source in (data, io.BytesIO(data)):
        again = read_npz(source, POLICY_MEMBERS, max_bytes=64 * MiB, where="p.npz")
        np.testing.assert_array_equal(again["control_map"], got["control_map"])


def test_headers_first_then_arrays(tmp_path: Path) -> None:
    path = _policy(tmp_path, n=7)
    headers = read_npz_headers(path, POLICY_MEMBERS, max_bytes=64 * MiB, where="p.npz")
    assert headers["control_map"].shape == (7, 4, 3, 2) and headers["control_map"].nbytes == 168
    assert headers["energy_axis_j"].dtype == np.float64 and headers["metadata"].shape == ()
    arrays = read_npz_arrays(path, headers, where="p.npz")
    assert arrays["control_map"].shape == (7, 4, 3, 2)


def test_member_declaring_1e14_elements_is_refused_quickly(tmp_path: Path) -> None:
    """Regression: numpy.load allocated it (_ArrayMemoryError)."""
    path = _policy(tmp_path)
    bad = _members_of(path, {"control_map.npy": _npy_header("|u1", (10**7, 10**7, 1, 1)) + bytes(64)})
    err = _within(1.0, 100, lambda: read_npz(bad, POLICY_MEMBERS, max_bytes=256 * MiB, where="p.npz"))
    assert "p.npz: member control_map.npy: header declares 100000000000000 data bytes" in str(err)
    # the same count, honestly declared by the zip too: refused by max_bytes
    honest = _zip_raw([("control_map.npy", b"", 0, 4_000_000_000)])  # (32-bit zip sizes)
    err = _within(1.0, 100, lambda: read_npz(honest, {"control_map": POLICY_MEMBERS["control_map"]},
                                             max_bytes=256 * MiB, where="p.npz"))
    assert "declares 4000000000 bytes uncompressed" in str(err)


def test_2gb_deflate_bomb_is_refused_within_a_second_and_100_mb() -> None:
    """Regression: 300 kB expanding to 2.1 GB was refused only after 15 s and 3.4 GB."""
    bomb = _bomb(2048 * MiB)
    assert len(bomb) < 3 * MiB
    spec = {"control_map": POLICY_MEMBERS["control_map"]}
    err = _within(1.0, 100, lambda: read_npz(bomb, spec, max_bytes=256 * MiB, where="bomb.npz"))
    assert "bomb.npz: member control_map.npy declares 2147483648 bytes uncompressed" in str(err)


def test_a_member_lying_about_its_size_is_cut_off_at_the_declared_size() -> None:
    """The zip and the .npy header both say 1000 bytes; the stream inflates to 2 GB."""
    bomb = _bomb(2048 * MiB, declared=128 + 1000, shape=(1000, 1, 1))
    spec = {"control_map": POLICY_MEMBERS["control_map"]}
    err = _within(1.0, 100, lambda: read_npz(bomb, spec, max_bytes=256 * MiB, where="bomb.npz"))
    assert "bomb.npz: member control_map.npy" in str(err)


def test_a_member_holding_more_than_its_header_declares(tmp_path: Path) -> None:
    path = _policy(tmp_path)
    bad = _members_of(path, {"control_mode.npy": _npy_header("|u1", (3,)) + bytes(10 * MiB)})
    err = _within(1.0, 100, lambda: read_npz(bad, POLICY_MEMBERS, max_bytes=256 * MiB, where="p.npz"))
    assert "member control_mode.npy: header declares 3 data bytes (shape (3,), uint8), but the member holds" in str(err)


@pytest.mark.parametrize("member, data, match", [
    ("control_mode.npy", _npy_header("|O", (3,)) + b"\x80\x04N.", r"object arrays \(pickled data\) are not allowed"),
    ("control_mode.npy", _npy_header("<i8", (3,)) + bytes(24), r"dtype int64 is not allowed \(kinds 'u'\)"),
    ("control_sigma.npy", _npy_header("<f4", (3,)) + bytes(12), "dtype float32 has item size 4; allowed"),
    ("energy_axis_j.npy", _npy_header("<f8", (2, 2)) + bytes(32), r"2 axes \(shape \(2, 2\)\); allowed \[1\]"),
    ("control_mode.npy", _npy_header([("a", "<u1")], (3,)) + bytes(3), "structured or sub-array dtype"),
    ("control_mode.npy", b"\x93NUMPY\x01\x00\xff\xff{garbage", "header of 65535 bytes"),
    ("control_mode.npy", b"\x93NUMPY\x03\x00\x10\x00\x00\x00" + b" " * 16, "unsupported .npy format version 3.0"),
    ("control_mode.npy", b"not an npy at all", "not a .npy array"),
    ("control_mode.npy", b"\x93NUMPY\x01\x00" + struct.pack("<H", 50) + b"{'descr': '|u1', 'shape': (3,), 'x': 1}".ljust(50),
     "bad .npy header"),
])
def test_bad_members_are_refused_naming_file_and_member(tmp_path: Path, member: str, data: bytes, match: str) -> None:
    bad = _members_of(_policy(tmp_path), {member: data})
    with pytest.raises(FileFormatError, match=rf"^p\.npz: member {member}: .*{match}"):
        read_npz(bad, POLICY_MEMBERS, max_bytes=64 * MiB, where="p.npz")


def test_unknown_missing_and_duplicate_members(tmp_path: Path) -> None:
    path = _policy(tmp_path)
    with pytest.raises(FileFormatError, match=r"p\.npz: unexpected member 'evil\.npy'"):
        read_npz(_members_of(path, add={"evil.npy": b""}), POLICY_MEMBERS, max_bytes=MiB, where="p.npz")
    with pytest.raises(FileFormatError, match=r"p\.npz: member temp_axis_c\.npy missing"):
        read_npz(_members_of(path, {"temp_axis_c.npy": None}), POLICY_MEMBERS, max_bytes=MiB, where="p.npz")
    dup = io.BytesIO(path.read_bytes())
    with pytest.warns(UserWarning, match="Duplicate name"), zipfile.ZipFile(dup, "a") as z:
        z.writestr("control_mode.npy", _npy_header("|u1", (3,)) + b"\x01\x02\x03")
    with pytest.raises(FileFormatError, match=r"p\.npz: member control_mode\.npy appears twice"):
        read_npz(dup.getvalue(), POLICY_MEMBERS, max_bytes=MiB, where="p.npz")


def test_truncated_corrupt_and_missing_archives(tmp_path: Path) -> None:
    data = _policy(tmp_path).read_bytes()
    for bad in (b"", data[: len(data) // 2], b"PK\x03\x04" + bytes(100), bytes(range(256))):
        with pytest.raises(FileFormatError, match=r"^p\.npz: "):
            read_npz(bad, POLICY_MEMBERS, max_bytes=MiB, where="p.npz")
    with pytest.raises(FileFormatError, match="no such file"):
        read_npz(tmp_path / "missing.npz", POLICY_MEMBERS, max_bytes=MiB, where="missing.npz")
    with pytest.raises(FileFormatError, match="is a directory"):
        read_npz(tmp_path, POLICY_MEMBERS, max_bytes=MiB, where="dir")


def test_total_size_limit_and_error_class(tmp_path: Path) -> None:
    path = _policy(tmp_path, n=200)  # control_map: 4800 bytes
    with pytest.raises(PolicyError, match=r"p\.npz: member .* declares \d+ bytes uncompressed; the members may hold 4000"):
        read_npz(path, POLICY_MEMBERS, max_bytes=4000, where="p.npz", error=PolicyError)


def test_fortran_order_and_byte_order(tmp_path: Path) -> None:
    a = np.asfortranarray(np.arange(24, dtype=">f8").reshape(2, 3, 4))
    buf = io.BytesIO()
    np.savez(buf, a=a)
    got = read_npz(buf.getvalue(), {"a": MemberSpec("f", (8,), (3,))}, max_bytes=MiB, where="a.npz")["a"]
    np.testing.assert_array_equal(got, a)


def test_the_load_policy_recipe(tmp_path: Path) -> None:
    """How mhems.policy can use the reader: the small members first, then the map's shape
    checked against the metadata and the axes, and only then the map itself."""
    import json

    path = _policy(tmp_path, n=6)
    data = path.read_bytes()
    headers = read_npz_headers(data, POLICY_MEMBERS, max_bytes=1 << 30, where=str(path), error=PolicyError)
    small = read_npz_arrays(data, {n: h for n, h in headers.items() if n != "control_map"}, where=str(path),
                            error=PolicyError)
    md = json.loads(str(small["metadata"][()]))
    want = (md["cycle_n_steps"], small["energy_axis_j"].size, small["mode_prev_axis"].size)
    want += (small["temp_axis_c"].size,) if md["with_theta"] else ()
    assert headers["control_map"].shape == want  # else: PolicyError before reading the map
    arrays = small | read_npz_arrays(data, {"control_map": headers["control_map"]}, where=str(path),
                                     error=PolicyError)
    pol = Policy(arrays["control_map"], arrays["control_mode"], arrays["control_sigma"], arrays["energy_axis_j"],
                 arrays["mode_prev_axis"], arrays["temp_axis_c"], md, where=str(path))
    assert pol.lookup(0, 0.0, 3, 20.0) in pol.controls + [(3, 0.0)]
