"""Fast CDR codecs: flat messages (``FlatCodec``: the plant's state in 1-3 us) and the route
preview (``PreviewCodec``)."""

from __future__ import annotations

from typing import Any

_CDR_HEADER = b"\x00\x01\x00\x00"  # plain CDR, little endian
_PRIMITIVES = {"boolean": ("?", 1), "octet": ("B", 1), "char": ("B", 1), "uint8": ("B", 1), "int8": ("b", 1),
               "uint16": ("H", 2), "int16": ("h", 2), "uint32": ("I", 4), "int32": ("i", 4),
               "uint64": ("Q", 8), "int64": ("q", 8), "float": ("f", 4), "double": ("d", 8)}


class FlatCodec:
    """CDR encoding of a message made of a ``std_msgs/Header`` (empty ``frame_id``) and
    primitive fields, with one ``struct`` format.

    The generated Python message classes cost 40-150 us per PlantState to (de)serialize
    (one Python property per field); this costs 1-3 us. The layout is derived from the
    message's own field list, and :meth:`verify` checks it against rclpy's serializer, so
    a node uses it only when it reproduces the generated type support exactly.

    ``values`` is the list a publisher fills (``slot(name)`` gives the index; a header
    ``h`` has slots ``h.sec`` and ``h.nanosec``); :meth:`encode` packs it.
    :meth:`decode` returns the tuple of the same slots, or None for a message it does not
    cover (a non-empty frame_id), which the caller then deserializes the usual way.
    """

    def __init__(self, msg_type: Any) -> None:
        import struct

        fmt = ["<"]
        offset = 0
        slots: list[tuple[str | None, Any]] = []  # (name, constant) per struct item
        for name, typ in msg_type.get_fields_and_field_types().items():
            if typ == "std_msgs/Header":
                items = [("i", 4, f"{name}.sec", 0), ("I", 4, f"{name}.nanosec", 0),
                         ("I", 4, None, 1), ("B", 1, None, 0)]  # frame_id "": length 1, NUL
            elif typ in _PRIMITIVES:
                code, size = _PRIMITIVES[typ]
                items = [(code, size, name, False if code == "?" else 0)]
            else:
                raise TypeError(f"{msg_type.__name__}.{name}: type {typ} is not flat")
            for code, size, slot, const in items:
                pad = (-offset) % size
                if pad:
                    fmt.append(f"{pad}x")
                    offset += pad
                fmt.append(code)
                offset += size
                slots.append((slot, const))
        self.msg_type = msg_type
        self._struct = struct.Struct("".join(fmt))
        self._names = [n for n, _ in slots]
        self._index = {n: i for i, n in enumerate(self._names) if n is not None}
        self._frame_len_slot = next(i for i, (n, c) in enumerate(slots) if n is None and c == 1) \
            if any(n is None for n, _ in slots) else None
        self.values: list[Any] = [c for _, c in slots]
        self.size = len(_CDR_HEADER) + self._struct.size

    def slot(self, name: str) -> int:
        return self._index[name]

    def encode(self, values: list[Any] | None = None) -> bytes:
        return _CDR_HEADER + self._struct.pack(*(self.values if values is None else values))

    def decode(self, data: bytes) -> tuple | None:
        if len(data) != self.size or data[:2] != _CDR_HEADER[:2]:
            return None
        t = self._struct.unpack_from(data, 4)
        if self._frame_len_slot is not None and t[self._frame_len_slot] != 1:
            return None
        return t

    def verify(self) -> str | None:
        """Compare with rclpy's (de)serialization on a message with a distinct value in
        every field; None if they agree, else what differs."""
        from rclpy.serialization import deserialize_message, serialize_message

        msg = self.msg_type()
        values = list(self.values)
        for i, name in enumerate(self._names):
            if name is None:
                continue
            field, _, sub = name.partition(".")
            if sub:
                v = 1000 + i
                setattr(getattr(msg, field).stamp, sub, v)
            else:
                typ = self.msg_type.get_fields_and_field_types()[field]
                v = bool(i % 2) if typ == "boolean" else (i + 0.25 if typ in ("double", "float") else i + 1)
                setattr(msg, field, v)
            values[i] = v
        ours = self.decode(serialize_message(msg))
        if ours is None or list(ours) != values:
            return f"decode: {ours} != {values}"
        back = deserialize_message(self.encode(values), self.msg_type)
        if back != msg:
            return "encode: rclpy decodes other values"
        return None


class PreviewCodec:
    """CDR encoding of a ``RoutePreview`` (empty ``frame_id``): a few ``struct`` packs and
    one numpy copy of the speeds, instead of the generated class's Python per element.

    Layout (plain CDR, little endian, offsets after the 4-byte encapsulation header):
    header.stamp.sec int32 @0, nanosec uint32 @4, frame_id "" (uint32 length 1, NUL) @8,
    step uint32 @16, step_s float64 @24, speed_m_s length uint32 @32 and float64 values
    @40, then the provider (uint32 length incl. NUL, bytes, NUL) aligned to 4.
    :meth:`verify` checks it against rclpy's serializer, so a node uses it only when it
    reproduces the generated type support exactly.
    """

    def __init__(self) -> None:
        import struct

        self._head = struct.Struct("<iII1x3xI4xdI")  # sec, nanosec, frame len, step, step_s, n
        self._u32 = struct.Struct("<I")

    def encode(self, sec: int, nanosec: int, step: int, step_s: float, speeds_m_s: Any, provider: str) -> bytes:
        """The CDR bytes of one preview (``speeds_m_s``: float64 array-like)."""
        import numpy as np

        v = np.ascontiguousarray(speeds_m_s, dtype="<f8")
        name = provider.encode("utf-8") + b"\x00"
        body = self._head.pack(sec, nanosec, 1, step, step_s, v.shape[0])
        if v.shape[0]:
            body += b"\x00" * 4 + v.tobytes()  # the values are aligned to 8 (rel. offset 40)
        pad = (-len(body)) % 4
        return _CDR_HEADER + body + b"\x00" * pad + self._u32.pack(len(name)) + name

    def decode(self, data: bytes) -> tuple | None:
        """(sec, nanosec, step, step_s, speeds float64 (H,), provider), or None for bytes it
        does not cover (another encapsulation, a non-empty frame_id, a truncated message)."""
        import numpy as np

        head = self._head
        if len(data) < 4 + head.size or data[:2] != _CDR_HEADER[:2]:
            return None
        sec, nanosec, frame_len, step, step_s, n = head.unpack_from(data, 4)
        if frame_len != 1:
            return None
        start = 4 + head.size + (4 if n else 0)
        end = start + 8 * n
        name_at = end + (-(end - 4)) % 4
        if n > 1_000_000 or name_at + 4 > len(data):
            return None
        (name_len,) = self._u32.unpack_from(data, name_at)
        if name_len < 1 or name_at + 4 + name_len > len(data):
            return None
        speeds = np.frombuffer(data, dtype="<f8", count=n, offset=start).astype(np.float64)
        provider = bytes(data[name_at + 4:name_at + 3 + name_len]).decode("utf-8", "replace")
        return sec, nanosec, step, step_s, speeds, provider

    def verify(self) -> str | None:
        """Compare with rclpy's (de)serialization; None if they agree, else what differs."""
        from rclpy.serialization import deserialize_message, serialize_message

        from mhems_interfaces.msg import RoutePreview

        for n, name in ((3, "perfect"), (0, "x"), (15, "noisy-ab")):
            msg = RoutePreview()
            msg.header.stamp.sec, msg.header.stamp.nanosec = 1234 + n, 567 + n
            msg.step, msg.step_s = 42 + n, 0.5 + n
            msg.speed_m_s = [0.25 * i + 1.0 for i in range(n)]
            msg.provider = name
            ours = self.decode(serialize_message(msg))
            want = (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.step, msg.step_s, list(msg.speed_m_s), name)
            if ours is None or (*ours[:4], list(ours[4]), ours[5]) != want:
                return f"decode: {ours} != {want}"
            back = deserialize_message(self.encode(*want), RoutePreview)
            if back != msg:
                return f"encode: rclpy decodes other values ({n} speeds, provider {name!r})"
        return None
