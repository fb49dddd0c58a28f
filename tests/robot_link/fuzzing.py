"""Byte-level mutations of protocol messages, shared by the parser and live-server fuzz tests."""

from __future__ import annotations

from hypothesis import strategies as st


def mutate(data: bytes, ops: list[tuple[int, int, int]]) -> bytes:
    """Apply ``(kind, position, byte)`` edits: 0 replace, 1 delete, 2 insert, 3 truncate."""
    out = bytearray(data)
    for kind, pos, byte in ops:
        if not out:
            out.append(byte)
            continue
        i = pos % len(out)
        if kind == 0:
            out[i] = byte
        elif kind == 1:
            del out[i]
        elif kind == 2:
            out.insert(i, byte)
        else:
            del out[i:]
    return bytes(out)


mutations = st.lists(
    st.tuples(st.integers(0, 3), st.integers(0, 10_000), st.integers(0, 255)),
    min_size=1,
    max_size=6,
)
