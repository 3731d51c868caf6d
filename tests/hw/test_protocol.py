"""Protocol 2.0 framing against the e-manual's example packets and the SDK's own CRC."""

import dynamixel_sdk as sdk
from hypothesis import given
from hypothesis import strategies as st

from hw import protocol as p

# https://emanual.robotis.com/docs/en/dxl/protocol2/ example packets
EMANUAL = {
    "ping id1": ("FF FF FD 00 01 03 00 01 19 4E", 1, p.PING, b""),
    "read id1 132 len4": ("FF FF FD 00 01 07 00 02 84 00 04 00 1D 15", 1, p.READ, bytes([0x84, 0, 4, 0])),
    "write id1 116 512": ("FF FF FD 00 01 09 00 03 74 00 00 02 00 00 CA 89", 1, p.WRITE,
                          bytes([0x74, 0, 0, 2, 0, 0])),
    "sync read 132 ids 1 2": ("FF FF FD 00 FE 09 00 82 84 00 04 00 01 02 CE FA", 0xFE, p.SYNC_READ,
                              bytes([0x84, 0, 4, 0, 1, 2])),
    "reboot id1": ("FF FF FD 00 01 03 00 08 2F 4E", 1, p.REBOOT, b""),
}


def test_build_matches_emanual_examples():
    for name, (hexstr, dxl_id, inst, params) in EMANUAL.items():
        assert p.build_packet(dxl_id, inst, params) == bytes.fromhex(hexstr), name


def test_status_example_and_parse():
    raw = bytes.fromhex("FF FF FD 00 01 08 00 55 00 A6 00 00 00 8C C0")  # Present Position 166
    assert p.build_status(1, 0, p.le_bytes(166, 4)) == raw
    (pkt,) = p.PacketParser().feed(raw)
    assert pkt.crc_ok and pkt.instruction == p.STATUS and pkt.error == 0
    assert p.le_value(pkt.params[1:]) == 166


@given(st.binary(max_size=300))
def test_crc_matches_sdk(data):
    assert p.crc16(data) == sdk.PacketHandler(2.0).updateCRC(0, list(data), len(data))


@given(st.lists(st.sampled_from([0xFF, 0xFD, 0x00, 0x12]), max_size=60))
def test_stuffing_round_trip_and_no_header_inside(body):
    body = bytes(body)
    stuffed = p.stuff(body)
    assert p.unstuff(stuffed) == body
    pkt = p.build_packet(3, p.WRITE, body)
    inner = pkt[4:-2]
    for i in range(len(inner) - 3):  # every FF FF FD inside the packet is followed by FD
        if inner[i:i + 3] == b"\xff\xff\xfd":
            assert inner[i + 3] == 0xFD
    (parsed,) = p.PacketParser().feed(b"\x00\xff" + pkt)  # garbage in front is skipped
    assert parsed.crc_ok and parsed.params == body


def test_parser_incremental_and_bad_crc():
    a = p.build_packet(1, p.PING)
    b = bytearray(p.build_packet(2, p.READ, bytes([0x84, 0, 4, 0])))
    b[-1] ^= 0xFF
    parser = p.PacketParser()
    out = []
    for byte in a + bytes(b):
        out += parser.feed(bytes([byte]))
    assert [(x.dxl_id, x.crc_ok) for x in out] == [(1, True), (2, False)]


def test_signed_encoding():
    assert p.le_value(p.le_bytes(-131, 4), signed=True) == -131
    assert p.le_value(p.le_bytes(-131, 4)) == 4294967165  # what the SDK hands back
