"""The button box wire protocol, shared by the RP2040 firmware (MicroPython) and the host bridge.

MicroPython-compatible on purpose: no dataclasses, no typing imports, no `from __future__`;
annotations use builtin names only. Copy this file to the board beside `app.py`.

Frame on the wire:   COBS( version u8 | type u8 | payload | crc16 u16 big-endian ) 0x00
  crc16 = CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over version, type and payload.

HELLO's layout is frozen across protocol versions, so a host can always read which version a box
speaks and say so, instead of silently dropping its frames.

Messages are plain dicts {"type": NAME, field: value...}:
  HELLO      proto u8, boot_id u32, fw str (<= 32 bytes utf-8)   box→host at boot / on request;
             host→box it is the request (fw "host")
  HEARTBEAT  t_ms u32, rx_corrupt u16, pending u8, led u8          both ways, every second
  TRIGGER    seq u32, t_ms u32 (box clock at the press edge), flags u8 (bit 0: long press),
             press_seq u32 (long press: seq of the TRIGGER sent at the start of the same hold)
  LED        pattern u8 (index into LED_PATTERNS)                  host→box
  ACK        seq u32                                               host→box
  ERROR      code u8                                               either way
"""

import struct

try:  # CPython: C implementation of exactly CRC-16/CCITT-FALSE
    from binascii import crc_hqx as _crc_hqx
except ImportError:  # MicroPython
    _crc_hqx = None

PROTOCOL_VERSION = 1
MAX_FRAME = 64  # decoded bytes; anything longer is garbage
BAUD = 115200

HELLO = "HELLO"
HEARTBEAT = "HEARTBEAT"
TRIGGER = "TRIGGER"
LED = "LED"
ACK = "ACK"
ERROR = "ERROR"

TYPE_CODES = {HELLO: 0x01, HEARTBEAT: 0x02, TRIGGER: 0x03, LED: 0x04, ACK: 0x05, ERROR: 0x06}
TYPE_NAMES = {code: name for name, code in TYPE_CODES.items()}

FLAG_LONG_PRESS = 0x01

LED_PATTERNS = ("idle", "armed", "measuring", "in", "out", "too_close", "fault")

# ERROR codes
E_UNKNOWN_LED = 1  # LED pattern index the box does not know
E_QUEUE_FULL = 2  # too many unacknowledged triggers: the oldest was dropped
E_BAD_VERSION = 3  # a frame of another protocol version arrived

_FIXED = {  # type -> struct format of a fixed-size payload
    HEARTBEAT: ">IHBB",
    TRIGGER: ">IIBI",
    LED: ">B",
    ACK: ">I",
    ERROR: ">B",
}
_HELLO_HEAD = ">BI"
_FW_MAX = 32
_U32 = 0xFFFFFFFF


def crc16(data, crc=0xFFFF):
    """CRC-16/CCITT-FALSE of `data` (bytes-like); check value b"123456789" -> 0x29B1."""
    if _crc_hqx is not None:
        return _crc_hqx(bytes(data), crc)
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            if crc & 0x8000:
                crc = ((crc << 1) ^ 0x1021) & 0xFFFF
            else:
                crc = (crc << 1) & 0xFFFF
    return crc


def cobs_encode(data: bytes) -> bytes:
    """Consistent Overhead Byte Stuffing: the result contains no 0x00."""
    out = bytearray(b"\x00")
    code_at = 0
    code = 1
    for byte in data:
        if byte == 0:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
        else:
            out.append(byte)
            code += 1
            if code == 0xFF:
                out[code_at] = code
                code_at = len(out)
                out.append(0)
                code = 1
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes):
    """Inverse of cobs_encode; None when `data` is not valid COBS (never raises)."""
    if not data or 0 in data:
        return None
    out = bytearray()
    i = 0
    n = len(data)
    while i < n:
        code = data[i]
        end = i + code
        if end > n:
            return None
        out.extend(data[i + 1 : end])
        i = end
        if code != 0xFF and i < n:
            out.append(0)
    return bytes(out)


def _payload(mtype, msg):
    if mtype == HELLO:
        fw = msg.get("fw", "").encode("utf-8")[:_FW_MAX]
        return struct.pack(_HELLO_HEAD, msg.get("proto", PROTOCOL_VERSION) & 0xFF, msg.get("boot_id", 0) & _U32) + fw
    if mtype == HEARTBEAT:
        return struct.pack(
            _FIXED[HEARTBEAT],
            msg["t_ms"] & _U32,
            min(msg.get("rx_corrupt", 0), 0xFFFF),
            min(msg.get("pending", 0), 0xFF),
            msg.get("led", 0) & 0xFF,
        )
    if mtype == TRIGGER:
        return struct.pack(
            _FIXED[TRIGGER], msg["seq"] & _U32, msg["t_ms"] & _U32, msg.get("flags", 0) & 0xFF, msg.get("press_seq", 0) & _U32
        )
    if mtype == LED:
        return struct.pack(_FIXED[LED], msg["pattern"] & 0xFF)
    if mtype == ACK:
        return struct.pack(_FIXED[ACK], msg["seq"] & _U32)
    if mtype == ERROR:
        return struct.pack(_FIXED[ERROR], msg["code"] & 0xFF)
    raise ValueError("unknown message type " + str(mtype))


def encode(msg: dict, version: int = PROTOCOL_VERSION) -> bytes:
    """One message dict -> one complete frame on the wire, delimiter included."""
    mtype = msg["type"]
    body = bytes((version & 0xFF, TYPE_CODES[mtype])) + _payload(mtype, msg)
    crc = crc16(body)
    return cobs_encode(body + bytes((crc >> 8, crc & 0xFF))) + b"\x00"


def _parse(mtype, payload):
    """Payload bytes -> message dict, or None if its length is wrong."""
    if mtype == HELLO:
        head = struct.calcsize(_HELLO_HEAD)
        if len(payload) < head or len(payload) > head + _FW_MAX:
            return None
        proto, boot_id = struct.unpack(_HELLO_HEAD, payload[:head])
        try:
            fw = payload[head:].decode("utf-8")
        except UnicodeError:
            return None
        return {"type": HELLO, "proto": proto, "boot_id": boot_id, "fw": fw}
    fmt = _FIXED[mtype]
    if len(payload) != struct.calcsize(fmt):
        return None
    v = struct.unpack(fmt, payload)
    if mtype == HEARTBEAT:
        return {"type": HEARTBEAT, "t_ms": v[0], "rx_corrupt": v[1], "pending": v[2], "led": v[3]}
    if mtype == TRIGGER:
        return {"type": TRIGGER, "seq": v[0], "t_ms": v[1], "flags": v[2], "press_seq": v[3]}
    if mtype == LED:
        return {"type": LED, "pattern": v[0]}
    if mtype == ACK:
        return {"type": ACK, "seq": v[0]}
    return {"type": ERROR, "code": v[0]}


class Decoder:
    """Byte stream -> messages. Corrupt frames are counted by reason and dropped, never raised;
    the decoder resynchronises at the next 0x00 delimiter.

    A HELLO of another protocol version is still returned (with its "proto"), so the host can
    report the mismatch; other frames of another version are counted in `foreign` and dropped.
    """

    REASONS = ("bad_cobs", "bad_crc", "truncated", "unknown_type", "bad_length", "oversize")

    def __init__(self, version: int = PROTOCOL_VERSION):
        self.version = version
        self._buf = bytearray()
        self._skipping = False  # inside an oversize frame: drop until the next delimiter
        self.frames_ok = 0
        self.foreign = 0
        self.counts = {}
        for reason in self.REASONS:
            self.counts[reason] = 0

    @property
    def corrupt(self) -> int:
        total = 0
        for reason in self.REASONS:
            total += self.counts[reason]
        return total

    def feed(self, data: bytes) -> list:
        out = []
        start = 0
        n = len(data)
        while start < n:
            end = data.find(b"\x00", start)
            if end < 0:
                self._take(data[start:])
                break
            self._take(data[start:end])
            if self._skipping:
                self._skipping = False
                self._buf = bytearray()
            elif self._buf:
                msg = self.decode_frame(bytes(self._buf))
                self._buf = bytearray()
                if msg is not None:
                    out.append(msg)
            start = end + 1
        return out

    def _take(self, chunk):
        if self._skipping or not chunk:
            return
        if len(self._buf) + len(chunk) > MAX_FRAME + 4:
            self.counts["oversize"] += 1
            self._skipping = True
            self._buf = bytearray()
            return
        self._buf.extend(chunk)

    def decode_frame(self, encoded: bytes):
        """One COBS frame without its delimiter -> message dict, or None (counted)."""
        raw = cobs_decode(encoded)
        if raw is None:
            self.counts["bad_cobs"] += 1
            return None
        if len(raw) < 4:
            self.counts["truncated"] += 1
            return None
        body = raw[:-2]
        if crc16(body) != (raw[-2] << 8) | raw[-1]:
            self.counts["bad_crc"] += 1
            return None
        version = body[0]
        mtype = TYPE_NAMES.get(body[1])
        if mtype is None:
            self.counts["unknown_type"] += 1
            return None
        if version != self.version and mtype != HELLO:
            self.foreign += 1
            return None
        msg = _parse(mtype, body[2:])
        if msg is None:
            self.counts["bad_length"] += 1
            return None
        self.frames_ok += 1
        return msg
