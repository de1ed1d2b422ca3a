"""ROS messages -> poses and image payloads -> BGR pixel arrays.

Messages come from two deserialisers (``mcap_ros2``'s dynamic decoder and
``rosbags``' typestore); both expose the ROS fields as attributes, so the
functions here only use attribute access.
"""

from __future__ import annotations

import math
import struct
from typing import TYPE_CHECKING, Any

from stages.decode.sources.base import CorruptImage, EncodedImage, ImagePayload, RawImage

if TYPE_CHECKING:
    import numpy as np

_CHANNELS = {
    "rgb8": 3,
    "bgr8": 3,
    "rgba8": 4,
    "bgra8": 4,
    "mono8": 1,
    "8uc1": 1,
    "8uc3": 3,
    "8uc4": 4,
    "mono16": 1,
    "16uc1": 1,
    "bayer_rggb8": 1,
    "bayer_bggr8": 1,
    "bayer_gbrg8": 1,
    "bayer_grbg8": 1,
    # packed 4:2:2, two bytes a pixel (U Y0 V Y1 or Y0 U Y1 V for each pair): what USB cameras send through
    # usb_cam and v4l2_camera. ROS's "yuv422" is UYVY and "yuv422_yuy2" YUYV, as cv_bridge converts them
    "uyvy": 2,
    "yuv422": 2,
    "yuyv": 2,
    "yuv422_yuy2": 2,
}
RAW_ENCODINGS = (
    "rgb8", "bgr8", "rgba8", "bgra8", "mono8", "mono16", "bayer_rggb8", "bayer_bggr8", "bayer_gbrg8", "bayer_grbg8",
    "yuv422", "uyvy", "yuv422_yuy2", "yuyv",
)  # fmt: skip
_PACKED_YUV_TO_BGR = {"uyvy": "COLOR_YUV2BGR_UYVY", "yuv422": "COLOR_YUV2BGR_UYVY", "yuyv": "COLOR_YUV2BGR_YUYV", "yuv422_yuy2": "COLOR_YUV2BGR_YUYV"}
# ROS names a Bayer pattern by its first row, OpenCV by its second (cv_bridge's mapping)
_BAYER_TO_BGR = {"bayer_rggb8": "COLOR_BayerBG2BGR", "bayer_bggr8": "COLOR_BayerRG2BGR", "bayer_gbrg8": "COLOR_BayerGR2BGR", "bayer_grbg8": "COLOR_BayerGB2BGR"}


class CorruptImageError(ValueError):
    """An image payload that cannot be turned into pixels (the frame is skipped and counted)."""


class OversizedImageError(CorruptImageError):
    """An image whose declared size is beyond ``decode.max_image_megapixels`` (refused before decoding)."""


class UnsupportedEncodingError(CorruptImageError):
    """A raw image in an encoding decode does not convert."""


def yaw_from_quaternion(x: float, y: float, z: float, w: float) -> float:
    """Heading (rotation about z) of a quaternion: atan2(2(wz + xy), 1 - 2(y^2 + z^2))."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def checked_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw of a quaternion after normalising it; NaN for a zero or non-finite quaternion."""
    n2 = x * x + y * y + z * z + w * w
    if not math.isfinite(n2) or n2 < 1e-12:
        return math.nan
    if abs(n2 - 1.0) > 1e-9:
        n = math.sqrt(n2)
        x, y, z, w = x / n, y / n, z / n, w / n
    return yaw_from_quaternion(x, y, z, w)


def wrap_angle(a: np.ndarray | float) -> Any:
    """Wrap to [-pi, pi)."""
    import numpy as np

    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def stamp_ns(stamp: Any) -> int:
    """builtin_interfaces/Time (or a rosbags ROS 1 time) -> ns."""
    sec = getattr(stamp, "sec", None)
    if sec is None:  # ROS 1 naming in some deserialisers
        sec = stamp.secs
        nsec = stamp.nsecs
    else:
        nsec = getattr(stamp, "nanosec", None)
        if nsec is None:
            nsec = stamp.nsec
    return int(sec) * 1_000_000_000 + int(nsec)


PoseReading = tuple[float, float, float, float, float, float, float, "int | None"]
"""(x, y, z, qx, qy, qz, qw, header stamp ns): a pose as the message holds it, before any frame convention."""


def pose_from_message(msgtype: str, msg: Any) -> PoseReading:
    """Position, orientation quaternion and header stamp of a supported pose message."""
    if msgtype in ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped"):
        pose = msg.pose.pose
    elif msgtype == "geometry_msgs/msg/PoseStamped":
        pose = msg.pose
    else:
        raise ValueError(f"not a pose message type: {msgtype}")
    p, q = pose.position, pose.orientation
    try:
        t = stamp_ns(msg.header.stamp)
    except AttributeError:
        t = None
    return float(p.x), float(p.y), float(p.z), float(q.x), float(q.y), float(q.z), float(q.w), t


def image_payload_from_message(msgtype: str, msg: Any) -> ImagePayload:
    """Pixels-to-be of a ``sensor_msgs`` image message, without decoding them yet."""
    if msgtype == "sensor_msgs/msg/CompressedImage":
        return EncodedImage(data=_as_buffer(msg.data), format=str(msg.format).lower())
    if msgtype == "sensor_msgs/msg/Image":
        return RawImage(
            width=int(msg.width),
            height=int(msg.height),
            encoding=str(msg.encoding).lower(),
            step=int(msg.step),
            is_bigendian=bool(msg.is_bigendian),
            data=_as_buffer(msg.data),
        )
    return CorruptImage(f"unsupported image message type {msgtype}")


def _as_buffer(data: Any) -> bytes | memoryview:
    import numpy as np

    if isinstance(data, (bytes, bytearray, memoryview)):
        return data
    if isinstance(data, np.ndarray):
        return memoryview(np.ascontiguousarray(data, dtype=np.uint8)).cast("B")
    return bytes(data)


# ---------------------------------------------------------------------------
# Header stamps straight from serialised bytes (used in the scan pass, where
# image messages are not deserialised).


def cdr_header_stamp(data: bytes | memoryview) -> int | None:
    """header.stamp of a CDR message whose first field is std_msgs/Header."""
    if len(data) < 12:
        return None
    little = data[1] & 1  # encapsulation: 0x0001 CDR_LE, 0x0000 CDR_BE (and PL variants)
    sec, nsec = struct.unpack_from("<iI" if little else ">iI", data, 4)
    return _valid_stamp(sec, nsec)


def ros1_header_stamp(data: bytes | memoryview) -> int | None:
    """header.stamp of a ROS 1 message whose first field is std_msgs/Header (seq, stamp)."""
    if len(data) < 12:
        return None
    sec, nsec = struct.unpack_from("<II", data, 4)
    return _valid_stamp(sec, nsec)


def _valid_stamp(sec: int, nsec: int) -> int | None:
    if sec < 0 or nsec >= 1_000_000_000 or (sec == 0 and nsec == 0):
        return None  # unset (0, 0) or garbage; small stamps are fine (simulation time starts at 0)
    return sec * 1_000_000_000 + nsec


_CDR_SKIP_POSE_COV = {"nav_msgs/msg/Odometry": 2, "geometry_msgs/msg/PoseWithCovarianceStamped": 1, "geometry_msgs/msg/PoseStamped": 1}


def cdr_pose(msgtype: str, data: bytes | memoryview) -> PoseReading:
    """Fast path for the three standard pose types in CDR: (x, y, z, qx, qy, qz, qw, header stamp).

    Reads header.stamp, skips header.frame_id (and Odometry's child_frame_id),
    then reads position and orientation. Raises ValueError on anything
    malformed; callers check it against the generic decoder once per channel.
    """
    strings = _CDR_SKIP_POSE_COV[msgtype]
    if len(data) < 12:
        raise ValueError("CDR message too short")
    e = "<" if data[1] & 1 else ">"
    try:
        sec, nsec = struct.unpack_from(e + "iI", data, 4)
        o = 12
        for _ in range(strings):
            o = (o - 4 + 3) // 4 * 4 + 4  # align 4 relative to the CDR body
            (n,) = struct.unpack_from(e + "I", data, o)
            o += 4 + n
        o = (o - 4 + 7) // 8 * 8 + 4
        x, y, z, qx, qy, qz, qw = struct.unpack_from(e + "7d", data, o)
    except struct.error as err:
        raise ValueError(f"CDR message too short for {msgtype}") from err
    return x, y, z, qx, qy, qz, qw, _valid_stamp(sec, nsec)


# ---------------------------------------------------------------------------
# Pixels


def raw_to_array(img: RawImage) -> np.ndarray:
    """A view (no copy where possible) of a raw image as HxWxC uint8/uint16 in its own channel order."""
    import numpy as np

    enc = img.encoding.lower()
    channels = _CHANNELS.get(enc)
    if channels is None:
        raise UnsupportedEncodingError(
            f"raw image encoding {img.encoding!r} is not supported (supported: {', '.join(RAW_ENCODINGS)})"
        )
    depth = 2 if enc in ("mono16", "16uc1") else 1
    w, h, step = img.width, img.height, img.step
    if w <= 0 or h <= 0:
        raise CorruptImageError(f"image size {w}x{h} is empty")
    if enc in _PACKED_YUV_TO_BGR and w % 2:
        raise CorruptImageError(f"{enc} packs pixels in pairs, but the image is {w} pixels wide (an odd width)")
    row = w * channels * depth
    if step < row:
        raise CorruptImageError(f"step {step} is shorter than a {w}-pixel {enc} row ({row} bytes)")
    if len(img.data) < step * (h - 1) + row:
        raise CorruptImageError(f"{len(img.data)} data bytes, {enc} {w}x{h} with step {step} needs {step * h}")
    buf = np.frombuffer(img.data, dtype=np.uint8, count=min(len(img.data), step * h))
    if buf.size < step * h:  # last row unpadded
        buf = np.concatenate([buf, np.zeros(step * h - buf.size, np.uint8)])
    rows = buf.reshape(h, step)[:, :row]
    if depth == 2:
        dtype = ">u2" if img.is_bigendian else "<u2"
        arr = np.ascontiguousarray(rows).view(dtype).reshape(h, w)
        return arr
    return rows.reshape(h, w, channels)


def raw_to_bgr(img: RawImage, crop: tuple[int, int, int, int] | None = None) -> np.ndarray:
    """A raw image as BGR uint8, cropped first (x0, y0, w, h) so conversion touches fewer pixels."""
    import numpy as np

    import cv2

    arr = raw_to_array(img)
    enc = img.encoding.lower()
    # demosaic the whole mosaic, unpack the whole 4:2:2 image: a crop at an odd offset would shift the pattern
    # or split a pixel pair
    if enc in _BAYER_TO_BGR or enc in _PACKED_YUV_TO_BGR:
        if enc in _BAYER_TO_BGR:
            bgr = cv2.cvtColor(arr.reshape(arr.shape[0], arr.shape[1]), getattr(cv2, _BAYER_TO_BGR[enc]))
        else:
            bgr = cv2.cvtColor(np.ascontiguousarray(arr), getattr(cv2, _PACKED_YUV_TO_BGR[enc]))
        if crop is not None:
            x0, y0, cw, ch = crop
            bgr = bgr[y0 : y0 + ch, x0 : x0 + cw]
        return np.ascontiguousarray(bgr)
    if crop is not None:
        x0, y0, cw, ch = crop
        arr = arr[y0 : y0 + ch, x0 : x0 + cw]
    if arr.dtype != np.uint8:  # 16-bit mono: full range 0..65535 -> 0..255
        arr = ((arr.astype(np.uint32) * 255 + 32767) // 65535).astype(np.uint8)
        return cv2.cvtColor(arr, cv2.COLOR_GRAY2BGR)
    if enc in ("rgb8",):
        return cv2.cvtColor(arr, cv2.COLOR_RGB2BGR)
    if enc in ("rgba8",):
        return cv2.cvtColor(arr, cv2.COLOR_RGBA2BGR)
    if enc in ("bgra8", "8uc4"):
        return cv2.cvtColor(arr, cv2.COLOR_BGRA2BGR)
    if enc in ("mono8", "8uc1"):
        return cv2.cvtColor(arr.reshape(arr.shape[0], arr.shape[1]), cv2.COLOR_GRAY2BGR)
    return np.ascontiguousarray(arr)  # bgr8 / 8uc3


def encoded_kind(img: EncodedImage) -> str:
    """'jpeg', 'png', 'webp' or 'unknown', from the leading bytes (the format string is often wrong)."""
    head = bytes(img.data[:12])
    if head[:3] == b"\xff\xd8\xff":
        return "jpeg"
    if head[:8] == b"\x89PNG\r\n\x1a\n":
        return "png"
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return "webp"
    return "unknown"


def webp_size(data: bytes | memoryview) -> tuple[int, int] | None:
    """(width, height) from a WebP's first chunk (VP8, VP8L or VP8X), or None."""
    if len(data) < 30:
        return None
    chunk = bytes(data[12:16])
    if chunk == b"VP8X":  # 24-bit canvas size minus one
        w = int.from_bytes(data[24:27], "little") + 1
        h = int.from_bytes(data[27:30], "little") + 1
    elif chunk == b"VP8L":  # 14-bit sizes minus one after the 0x2f signature
        bits = int.from_bytes(data[21:25], "little")
        w, h = (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    elif chunk == b"VP8 ":  # key frame header: start code, then 14-bit sizes
        if bytes(data[23:26]) != b"\x9d\x01\x2a":
            return None
        w = int.from_bytes(data[26:28], "little") & 0x3FFF
        h = int.from_bytes(data[28:30], "little") & 0x3FFF
    else:
        return None
    return (w, h) if w and h else None


def jpeg_info(data: bytes | memoryview) -> tuple[int, int, int] | None:
    """(width, height, components) from a JPEG's SOF marker, or None if it cannot be found."""
    n = len(data)
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # EOI / start of scan before any SOF
            return None
        seg_len = (data[i + 2] << 8) | data[i + 3]
        if 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC):
            if i + 10 > n:
                return None
            h = (data[i + 5] << 8) | data[i + 6]
            w = (data[i + 7] << 8) | data[i + 8]
            comps = data[i + 9]
            if w == 0 or h == 0:
                return None
            return w, h, comps
        i += 2 + seg_len
    return None


def png_size(data: bytes | memoryview) -> tuple[int, int] | None:
    if len(data) < 24 or bytes(data[12:16]) != b"IHDR":
        return None
    w, h = struct.unpack_from(">II", data, 16)
    return (w, h) if w and h else None


def corrupt_reason(payload: ImagePayload) -> str | None:
    return payload.reason if isinstance(payload, CorruptImage) else None
