"""H.264 access units out of our own MPEG-TS bytes, with numpy, for the reader's fast path.

Why not libavformat: PyAV's `av.open` always runs `avformat_find_stream_info`, which decodes the
first keyframe only to learn what the index already tells us (≈40 ms a window on a loaded 2-core
box, a keyframe decoded twice). Our segments come from one muxer with one video stream and one
PES per frame (FFmpeg's mpegts muxer), so splitting them needs only the TS header rules below;
`repair.scan_ts` and ffprobe in the tests check the same layout independently.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

TS_PACKET = 188
SYNC = 0x47


@dataclass(frozen=True, slots=True)
class AccessUnit:
    pts: int | None
    data: bytes  # Annex B H.264 of one frame (the PES payload)


def packets(data: bytes | memoryview) -> np.ndarray:
    """Whole 188-byte packets as an (n, 188) uint8 view; stops at the first lost sync byte."""
    n = len(data) // TS_PACKET
    pk = np.frombuffer(data, np.uint8, count=n * TS_PACKET).reshape(n, TS_PACKET)
    bad = np.flatnonzero(pk[:, 0] != SYNC)
    return pk[: bad[0]] if len(bad) else pk


def pids(pk: np.ndarray) -> np.ndarray:
    return ((pk[:, 1].astype(np.int32) & 0x1F) << 8) | pk[:, 2]


def find_pids(pk: np.ndarray, pid: np.ndarray | None = None) -> tuple[int, int | None]:
    """(PMT PID, H.264 video PID) from the first PAT and PMT in the packets (video None if absent)."""
    pid = pids(pk) if pid is None else pid
    pusi = (pk[:, 1] & 0x40) != 0
    pat = np.flatnonzero((pid == 0) & pusi)
    if not len(pat):
        return 0x1000, None
    p = pk[pat[0]]
    s = 5 + int(p[4])  # after the pointer field
    pmt_pid = ((int(p[s + 10]) & 0x1F) << 8) | int(p[s + 11])
    pmt = np.flatnonzero((pid == pmt_pid) & pusi)
    if not len(pmt):
        return pmt_pid, None
    p = pk[pmt[0]]
    s = 5 + int(p[4])
    section_len = ((int(p[s + 1]) & 0x0F) << 8) | int(p[s + 2])
    info_len = ((int(p[s + 10]) & 0x0F) << 8) | int(p[s + 11])
    k = s + 12 + info_len
    end = min(s + 3 + section_len - 4, TS_PACKET)
    while k + 5 <= end:
        stype = int(p[k])
        epid = ((int(p[k + 1]) & 0x1F) << 8) | int(p[k + 2])
        if stype == 0x1B:  # H.264
            return pmt_pid, epid
        k += 5 + (((int(p[k + 3]) & 0x0F) << 8) | int(p[k + 4]))
    return pmt_pid, None


def pes_pts(b: bytes | np.ndarray) -> int | None:
    """The PTS of a PES header at the start of `b`, or None."""
    if len(b) < 14 or b[0] != 0 or b[1] != 0 or b[2] != 1 or not (b[7] & 0x80):
        return None
    v = [int(x) for x in b[9:14]]
    return ((v[0] >> 1) & 7) << 30 | v[1] << 22 | (v[2] >> 1) << 15 | v[3] << 7 | (v[4] >> 1)


def ends_pes(packet: np.ndarray) -> bool:
    """Whether this TS packet is the last of its PES, as FFmpeg's muxer writes them.

    The muxer fills every packet of a PES with payload and pads only the last one, with an
    adaptation field of stuffing: so a packet that carries stuffing ends its PES, and a PES cut
    short by a crash (its last whole packet a full one) shows none. A PES whose end exactly fills
    its last packet shows none either: that frame is not trusted (the safe side)."""
    afc = (int(packet[3]) >> 4) & 3
    if not afc & 2:
        return False
    af_len = int(packet[4])
    if af_len == 0:
        return True  # one byte of stuffing: the length byte alone
    flags = int(packet[5])
    used = 1 + (6 if flags & 0x10 else 0) + (6 if flags & 0x08 else 0) + (1 if flags & 0x04 else 0)
    return af_len > used and bool(np.all(packet[5 + used : 5 + af_len] == 0xFF))


def access_units(data: bytes | memoryview, video_pid: int | None = None) -> list[AccessUnit]:
    """Every whole PES of the video PID in `data`, which must start on a packet boundary.

    A PES whose start is not in `data` is skipped (no header, so no frame to decode)."""
    pk = packets(data)
    pid = pids(pk)
    if video_pid is None:
        video_pid = find_pids(pk, pid)[1]
        if video_pid is None:
            return []
    vid = pk[pid == video_pid]
    if not len(vid):
        return []
    afc = (vid[:, 3] >> 4) & 3
    start = np.where(afc & 2, 5 + vid[:, 4].astype(np.int32), 4)
    start = np.where(afc & 1, np.minimum(start, TS_PACKET), TS_PACKET)  # afc 2: no payload at all
    # Flatten the payloads in order: row-major boolean indexing keeps packet order.
    cols = np.arange(TS_PACKET, dtype=np.int32)
    flat = vid[cols[None, :] >= start[:, None]]
    lengths = TS_PACKET - start
    ends = np.cumsum(lengths)
    begins = ends - lengths
    unit_starts = np.flatnonzero((vid[:, 1] & 0x40) != 0)
    out = []
    raw = flat.tobytes()
    for k, i in enumerate(unit_starts):
        a = int(begins[i])
        b = int(ends[unit_starts[k + 1] - 1]) if k + 1 < len(unit_starts) else int(ends[-1])
        pes = raw[a:b]
        if len(pes) < 9 or pes[:3] != b"\x00\x00\x01":
            continue
        out.append(AccessUnit(pes_pts(pes), pes[9 + pes[8] :]))
    return out
