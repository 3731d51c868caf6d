"""Dynamixel Protocol 2.0 framing: CRC-16, byte stuffing, packet build and an incremental parser.

Shared by the servo emulator (which must speak the wire format exactly) and the tests. The host
side talks through dynamixel-sdk; this module is an independent implementation so that the
emulator is not checked against itself (tests compare it to the e-manual's example packets).

Packet layout (https://emanual.robotis.com/docs/en/dxl/protocol2/):
    FF FF FD 00 | ID | LEN_L LEN_H | INST | PARAMS... | CRC_L CRC_H
LEN counts INST + PARAMS + CRC *after* stuffing. Status packets use INST 0x55 and carry the
servo's error byte as the first parameter.
"""

from __future__ import annotations

import dataclasses

HEADER = b"\xff\xff\xfd\x00"
BROADCAST_ID = 0xFE
MAX_PACKET_LEN = 1024 + 7  # the SDK's RXPACKET_MAX_LEN / TXPACKET_MAX_LEN

# Instructions.
PING = 0x01
READ = 0x02
WRITE = 0x03
REG_WRITE = 0x04
ACTION = 0x05
FACTORY_RESET = 0x06
REBOOT = 0x08
CLEAR = 0x10
STATUS = 0x55
SYNC_READ = 0x82
SYNC_WRITE = 0x83
FAST_SYNC_READ = 0x8A
BULK_READ = 0x92
BULK_WRITE = 0x93

# Status error byte: bit 7 = Alert (hardware error; see Hardware Error Status), bits 0-6 = number.
ERR_RESULT_FAIL = 1
ERR_INSTRUCTION = 2
ERR_CRC = 3
ERR_DATA_RANGE = 4
ERR_DATA_LENGTH = 5
ERR_DATA_LIMIT = 6
ERR_ACCESS = 7
ERRBIT_ALERT = 0x80


def _make_crc_table() -> list[int]:
    # CRC-16 (polynomial 0x8005, initial value 0, no reflection), as in the e-manual's C listing.
    table = []
    for i in range(256):
        crc = i << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x8005) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return table


_CRC_TABLE = _make_crc_table()


def crc16(data: bytes | bytearray) -> int:
    crc = 0
    for b in data:
        crc = ((crc << 8) ^ _CRC_TABLE[((crc >> 8) ^ b) & 0xFF]) & 0xFFFF
    return crc


def stuff(body: bytes) -> bytes:
    """Insert 0xFD after every FF FF FD inside INST+PARAMS so no header appears mid-packet."""
    out = bytearray()
    for b in body:
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            out.append(0xFD)
    return bytes(out)


def unstuff(body: bytes) -> bytes:
    """Inverse of `stuff`: drop the 0xFD that follows FF FF FD."""
    out = bytearray()
    i = 0
    while i < len(body):
        b = body[i]
        out.append(b)
        if b == 0xFD and len(out) >= 3 and out[-3] == 0xFF and out[-2] == 0xFF:
            if i + 1 < len(body) and body[i + 1] == 0xFD:
                i += 1  # skip the stuffing byte
        i += 1
    return bytes(out)


def build_packet(dxl_id: int, instruction: int, params: bytes = b"", *, stuffing: bool = True) -> bytes:
    """One complete packet with header, length and CRC. `stuffing=False` only for the Fast Sync
    Read reply, which the protocol sends unstuffed."""
    body = bytes([instruction]) + bytes(params)
    if stuffing:
        body = stuff(body)
    length = len(body) + 2
    head = HEADER + bytes([dxl_id, length & 0xFF, length >> 8])
    pkt = head + body
    crc = crc16(pkt)
    return pkt + bytes([crc & 0xFF, crc >> 8])


def build_status(dxl_id: int, error: int, params: bytes = b"") -> bytes:
    return build_packet(dxl_id, STATUS, bytes([error & 0xFF]) + bytes(params))


@dataclasses.dataclass(frozen=True)
class Packet:
    dxl_id: int
    instruction: int
    params: bytes  # unstuffed; for a status packet params[0] is the error byte
    crc_ok: bool
    raw: bytes

    @property
    def error(self) -> int:
        if self.instruction != STATUS:
            raise ValueError("only status packets carry an error byte")
        return self.params[0]


class PacketParser:
    """Incremental parser: `feed(bytes)` returns the complete packets found so far.

    Resynchronises on the header like a servo does: garbage before `FF FF FD 00` is dropped, a
    length beyond the protocol maximum discards the header and searches again. Packets with a bad
    CRC are returned with `crc_ok=False` so the emulator can answer with a CRC error.
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[Packet]:
        self._buf.extend(data)
        packets = []
        while True:
            start = self._buf.find(HEADER)
            if start < 0:
                # keep a possible partial header at the end
                keep = max(0, len(self._buf) - 3)
                del self._buf[:keep]
                return packets
            if start:
                del self._buf[:start]
            if len(self._buf) < 7:
                return packets
            length = self._buf[5] | (self._buf[6] << 8)
            if length < 3 or length + 7 > MAX_PACKET_LEN:
                del self._buf[:1]
                continue
            total = 7 + length
            if len(self._buf) < total:
                return packets
            raw = bytes(self._buf[:total])
            del self._buf[:total]
            crc_ok = crc16(raw[:-2]) == (raw[-2] | (raw[-1] << 8))
            body = unstuff(raw[7:-2])
            packets.append(Packet(raw[4], body[0], body[1:], crc_ok, raw))


def le_bytes(value: int, size: int) -> bytes:
    """Little-endian two's complement encoding of a signed or unsigned integer."""
    return int(value & ((1 << (8 * size)) - 1)).to_bytes(size, "little")


def le_value(data: bytes | list[int], signed: bool = False) -> int:
    return int.from_bytes(bytes(data), "little", signed=signed)
