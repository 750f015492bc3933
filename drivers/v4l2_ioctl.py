"""The V4L2 kernel ABI (linux/videodev2.h) as ctypes structs, ioctl numbers and constants.

Only what courtside uses. Layouts match the 64-bit kernel headers (sizes are asserted at import,
so a wrong field breaks loudly instead of corrupting memory). The fake device in
hw_mocks/v4l2_device.py decodes the very same structs, so driver and mock share one ABI.
"""

from __future__ import annotations

import ctypes
from ctypes import c_char, c_int32, c_long, c_uint8, c_uint32, c_ulong, c_void_p


# --------------------------------------------------------------------------- ioctl numbers
def _ioc(direction: int, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


def _iow(nr: int, struct: type) -> int:
    return _ioc(1, nr, ctypes.sizeof(struct))


def _iowr(nr: int, struct: type) -> int:
    return _ioc(3, nr, ctypes.sizeof(struct))


def _ior(nr: int, struct: type) -> int:
    return _ioc(2, nr, ctypes.sizeof(struct))


def fourcc(code: str) -> int:
    a, b, c, d = (code + "    ")[:4].encode("ascii")
    return a | (b << 8) | (c << 16) | (d << 24)


def fourcc_str(value: int) -> str:
    return bytes((value >> s) & 0xFF for s in (0, 8, 16, 24)).decode("ascii", "replace").rstrip(" \0")


# --------------------------------------------------------------------------- structs
class v4l2_capability(ctypes.Structure):
    _fields_ = [
        ("driver", c_char * 16),
        ("card", c_char * 32),
        ("bus_info", c_char * 32),
        ("version", c_uint32),
        ("capabilities", c_uint32),
        ("device_caps", c_uint32),
        ("reserved", c_uint32 * 3),
    ]


class v4l2_fmtdesc(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("type", c_uint32),
        ("flags", c_uint32),
        ("description", c_char * 32),
        ("pixelformat", c_uint32),
        ("mbus_code", c_uint32),
        ("reserved", c_uint32 * 3),
    ]


class v4l2_pix_format(ctypes.Structure):
    _fields_ = [
        ("width", c_uint32),
        ("height", c_uint32),
        ("pixelformat", c_uint32),
        ("field", c_uint32),
        ("bytesperline", c_uint32),
        ("sizeimage", c_uint32),
        ("colorspace", c_uint32),
        ("priv", c_uint32),
        ("flags", c_uint32),
        ("ycbcr_enc", c_uint32),
        ("quantization", c_uint32),
        ("xfer_func", c_uint32),
    ]


class _format_union(ctypes.Union):
    # v4l2_window holds pointers, which gives the kernel union 8-byte alignment.
    _fields_ = [("pix", v4l2_pix_format), ("raw_data", c_uint8 * 200), ("_align", c_void_p)]


class v4l2_format(ctypes.Structure):
    _fields_ = [("type", c_uint32), ("fmt", _format_union)]


class v4l2_frmsize_discrete(ctypes.Structure):
    _fields_ = [("width", c_uint32), ("height", c_uint32)]


class v4l2_frmsize_stepwise(ctypes.Structure):
    _fields_ = [
        ("min_width", c_uint32),
        ("max_width", c_uint32),
        ("step_width", c_uint32),
        ("min_height", c_uint32),
        ("max_height", c_uint32),
        ("step_height", c_uint32),
    ]


class _frmsize_union(ctypes.Union):
    _fields_ = [("discrete", v4l2_frmsize_discrete), ("stepwise", v4l2_frmsize_stepwise)]


class v4l2_frmsizeenum(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("pixel_format", c_uint32),
        ("type", c_uint32),
        ("u", _frmsize_union),
        ("reserved", c_uint32 * 2),
    ]


class v4l2_fract(ctypes.Structure):
    _fields_ = [("numerator", c_uint32), ("denominator", c_uint32)]


class v4l2_frmival_stepwise(ctypes.Structure):
    _fields_ = [("min", v4l2_fract), ("max", v4l2_fract), ("step", v4l2_fract)]


class _frmival_union(ctypes.Union):
    _fields_ = [("discrete", v4l2_fract), ("stepwise", v4l2_frmival_stepwise)]


class v4l2_frmivalenum(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("pixel_format", c_uint32),
        ("width", c_uint32),
        ("height", c_uint32),
        ("type", c_uint32),
        ("u", _frmival_union),
        ("reserved", c_uint32 * 2),
    ]


class v4l2_captureparm(ctypes.Structure):
    _fields_ = [
        ("capability", c_uint32),
        ("capturemode", c_uint32),
        ("timeperframe", v4l2_fract),
        ("extendedmode", c_uint32),
        ("readbuffers", c_uint32),
        ("reserved", c_uint32 * 4),
    ]


class _parm_union(ctypes.Union):
    _fields_ = [("capture", v4l2_captureparm), ("raw_data", c_uint8 * 200)]


class v4l2_streamparm(ctypes.Structure):
    _fields_ = [("type", c_uint32), ("parm", _parm_union)]


class v4l2_requestbuffers(ctypes.Structure):
    _fields_ = [
        ("count", c_uint32),
        ("type", c_uint32),
        ("memory", c_uint32),
        ("capabilities", c_uint32),
        ("flags", c_uint8),
        ("reserved", c_uint8 * 3),
    ]


class timeval(ctypes.Structure):
    _fields_ = [("tv_sec", c_long), ("tv_usec", c_long)]


class v4l2_timecode(ctypes.Structure):
    _fields_ = [
        ("type", c_uint32),
        ("flags", c_uint32),
        ("frames", c_uint8),
        ("seconds", c_uint8),
        ("minutes", c_uint8),
        ("hours", c_uint8),
        ("userbits", c_uint8 * 4),
    ]


class _buffer_m(ctypes.Union):
    _fields_ = [("offset", c_uint32), ("userptr", c_ulong), ("planes", c_void_p), ("fd", c_int32)]


class v4l2_buffer(ctypes.Structure):
    _fields_ = [
        ("index", c_uint32),
        ("type", c_uint32),
        ("bytesused", c_uint32),
        ("flags", c_uint32),
        ("field", c_uint32),
        ("timestamp", timeval),
        ("timecode", v4l2_timecode),
        ("sequence", c_uint32),
        ("memory", c_uint32),
        ("m", _buffer_m),
        ("length", c_uint32),
        ("reserved2", c_uint32),
        ("request_fd", c_int32),
    ]


class v4l2_control(ctypes.Structure):
    _fields_ = [("id", c_uint32), ("value", c_int32)]


class v4l2_queryctrl(ctypes.Structure):
    _fields_ = [
        ("id", c_uint32),
        ("type", c_uint32),
        ("name", c_char * 32),
        ("minimum", c_int32),
        ("maximum", c_int32),
        ("step", c_int32),
        ("default_value", c_int32),
        ("flags", c_uint32),
        ("reserved", c_uint32 * 2),
    ]


_SIZES = {
    v4l2_capability: 104,
    v4l2_fmtdesc: 64,
    v4l2_format: 208,
    v4l2_frmsizeenum: 44,
    v4l2_frmivalenum: 52,
    v4l2_streamparm: 204,
    v4l2_requestbuffers: 20,
    v4l2_buffer: 88,
    v4l2_control: 8,
    v4l2_queryctrl: 68,
}
if ctypes.sizeof(c_long) == 8:  # the sizes above are the 64-bit ABI
    for _s, _n in _SIZES.items():
        assert ctypes.sizeof(_s) == _n, f"{_s.__name__} is {ctypes.sizeof(_s)} bytes, kernel has {_n}"

# --------------------------------------------------------------------------- ioctls
VIDIOC_QUERYCAP = _ior(0, v4l2_capability)
VIDIOC_ENUM_FMT = _iowr(2, v4l2_fmtdesc)
VIDIOC_G_FMT = _iowr(4, v4l2_format)
VIDIOC_S_FMT = _iowr(5, v4l2_format)
VIDIOC_REQBUFS = _iowr(8, v4l2_requestbuffers)
VIDIOC_QUERYBUF = _iowr(9, v4l2_buffer)
VIDIOC_QBUF = _iowr(15, v4l2_buffer)
VIDIOC_DQBUF = _iowr(17, v4l2_buffer)
VIDIOC_STREAMON = _iow(18, ctypes.c_int)
VIDIOC_STREAMOFF = _iow(19, ctypes.c_int)
VIDIOC_G_PARM = _iowr(21, v4l2_streamparm)
VIDIOC_S_PARM = _iowr(22, v4l2_streamparm)
VIDIOC_G_CTRL = _iowr(27, v4l2_control)
VIDIOC_S_CTRL = _iowr(28, v4l2_control)
VIDIOC_QUERYCTRL = _iowr(36, v4l2_queryctrl)
VIDIOC_ENUM_FRAMESIZES = _iowr(74, v4l2_frmsizeenum)
VIDIOC_ENUM_FRAMEINTERVALS = _iowr(75, v4l2_frmivalenum)

IOCTL_NAMES = {v: k.removeprefix("VIDIOC_") for k, v in dict(globals()).items() if k.startswith("VIDIOC_")}

# --------------------------------------------------------------------------- constants
V4L2_BUF_TYPE_VIDEO_CAPTURE = 1
V4L2_MEMORY_MMAP = 1

V4L2_CAP_VIDEO_CAPTURE = 0x00000001
V4L2_CAP_STREAMING = 0x04000000
V4L2_CAP_DEVICE_CAPS = 0x80000000
V4L2_CAP_TIMEPERFRAME = 0x1000

V4L2_FMT_FLAG_COMPRESSED = 0x0001

V4L2_FRMSIZE_TYPE_DISCRETE = 1
V4L2_FRMSIZE_TYPE_CONTINUOUS = 2
V4L2_FRMSIZE_TYPE_STEPWISE = 3
V4L2_FRMIVAL_TYPE_DISCRETE = 1
V4L2_FRMIVAL_TYPE_CONTINUOUS = 2
V4L2_FRMIVAL_TYPE_STEPWISE = 3

V4L2_FIELD_ANY = 0
V4L2_FIELD_NONE = 1
V4L2_FIELD_TOP = 2
V4L2_FIELD_BOTTOM = 3
V4L2_FIELD_INTERLACED = 4
V4L2_FIELD_SEQ_TB = 5
V4L2_FIELD_SEQ_BT = 6
V4L2_FIELD_ALTERNATE = 7
V4L2_FIELD_INTERLACED_TB = 8
V4L2_FIELD_INTERLACED_BT = 9

V4L2_BUF_FLAG_MAPPED = 0x0001
V4L2_BUF_FLAG_QUEUED = 0x0002
V4L2_BUF_FLAG_DONE = 0x0004
V4L2_BUF_FLAG_ERROR = 0x0040
V4L2_BUF_FLAG_TIMESTAMP_MASK = 0x0000E000
V4L2_BUF_FLAG_TIMESTAMP_UNKNOWN = 0x00000000
V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC = 0x00002000
V4L2_BUF_FLAG_TIMESTAMP_COPY = 0x00004000
V4L2_BUF_FLAG_TSTAMP_SRC_MASK = 0x00070000
V4L2_BUF_FLAG_TSTAMP_SRC_EOF = 0x00000000
V4L2_BUF_FLAG_TSTAMP_SRC_SOE = 0x00010000

V4L2_CTRL_FLAG_DISABLED = 0x0001
V4L2_CTRL_FLAG_INACTIVE = 0x0010

V4L2_CID_EXPOSURE = 0x00980911
V4L2_CID_GAIN = 0x00980913
V4L2_CID_EXPOSURE_AUTO = 0x009A0901
V4L2_CID_EXPOSURE_ABSOLUTE = 0x009A0902  # units of 100 µs
V4L2_CID_ANALOGUE_GAIN = 0x009E0903
V4L2_EXPOSURE_AUTO = 0
V4L2_EXPOSURE_MANUAL = 1

PIX_GREY = fourcc("GREY")
PIX_YUYV = fourcc("YUYV")
PIX_UYVY = fourcc("UYVY")
PIX_NV12 = fourcc("NV12")
PIX_MJPEG = fourcc("MJPG")

FIELD_ORDER = {
    V4L2_FIELD_INTERLACED: "interlaced",
    V4L2_FIELD_INTERLACED_TB: "top_first",
    V4L2_FIELD_INTERLACED_BT: "bottom_first",
    V4L2_FIELD_SEQ_TB: "seq_top_first",
    V4L2_FIELD_SEQ_BT: "seq_bottom_first",
    V4L2_FIELD_ALTERNATE: "alternate",
}
