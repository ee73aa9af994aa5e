"""A fast CDR codec for flat messages (``FlatCodec``): the plant's state in 1-3 us."""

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


