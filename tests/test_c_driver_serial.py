"""The C firmware's serial framing against the Python framing (firmware_protocol's
serial_framing): the same bytes on the wire for every frame, and its byte-at-a-time
deframer takes the Python's frames, rejects a corrupted one, and resynchronises."""

from __future__ import annotations

import ctypes

from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_protocol.serial_framing import frame_crc, serial_frame
from hil.c_firmware import load_library

LIB = load_library()
LIB.serial_encode_frame.restype = ctypes.c_size_t
LIB.serial_encode_frame.argtypes = [ctypes.c_uint16, ctypes.c_char_p, ctypes.c_uint8, ctypes.c_char_p,
                                    ctypes.c_size_t]
LIB.serial_crc16.restype = ctypes.c_uint16
LIB.serial_crc16.argtypes = [ctypes.c_char_p, ctypes.c_size_t]
LIB.serial_rx_byte.restype = ctypes.c_bool

ids = st.integers(0, 0x7FF)
payloads = st.binary(min_size=0, max_size=8)


class Deframer:
    """struct serial_rx, held in a buffer larger than it (its size is the C's business)."""

    def __init__(self) -> None:
        self.state = ctypes.create_string_buffer(256)
        LIB.serial_rx_init(self.state)

    def feed(self, wire: bytes) -> list[tuple[int, bytes]]:
        frames = []
        ident, length = ctypes.c_uint16(), ctypes.c_uint8()
        data = ctypes.create_string_buffer(8)
        for byte in wire:
            if LIB.serial_rx_byte(self.state, ctypes.c_uint8(byte), ctypes.byref(ident), data, ctypes.byref(length)):
                frames.append((ident.value, data.raw[:length.value]))
        return frames


def c_frame(ident: int, data: bytes) -> bytes:
    out = ctypes.create_string_buffer(32)
    n = LIB.serial_encode_frame(ident, data, len(data), out, len(out))
    return out.raw[:n]


@settings(max_examples=400, deadline=None)
@given(ids, payloads)
def test_the_c_frames_are_byte_for_byte_the_pythons(ident, data):
    assert c_frame(ident, data) == serial_frame(ident.to_bytes(2, "little"), data)
    assert LIB.serial_crc16(ident.to_bytes(2, "little") + data, 2 + len(data)) == \
        frame_crc(ident.to_bytes(2, "little") + data)


@settings(max_examples=200, deadline=None)
@given(st.lists(st.tuples(ids, payloads), min_size=1, max_size=6), st.data())
def test_the_c_deframer_takes_python_frames_and_drops_a_corrupted_one(frames, draw):
    wire = [bytearray(serial_frame(i.to_bytes(2, "little"), d)) for i, d in frames]
    bad = draw.draw(st.integers(0, len(wire) - 1))
    at = draw.draw(st.integers(1, len(wire[bad]) - 2))  # inside the frame, not a delimiter
    flip = draw.draw(st.integers(1, 255))
    wire[bad][at] ^= flip
    if wire[bad][at] == 0:
        wire[bad][at] = 0x01 if flip != 1 else 0x02  # a 0x00 would only split the frame
    got = Deframer().feed(b"".join(wire))
    expected = [f for k, f in enumerate(frames) if k != bad]
    assert got == expected  # CRC-16 catches any error within 16 bits; a COBS code byte hit fails COBS or the CRC
