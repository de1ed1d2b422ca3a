"""Foxglove-schema messages in MCAP (JSON encoding).

``foxglove.CompressedImage``, ``foxglove.RawImage`` and ``foxglove.PoseInFrame``
as written by the Foxglove SDKs with ``message_encoding = "json"`` (bytes
fields are base64). Protobuf-encoded Foxglove channels need the ``protobuf``
package, which hyperdcm-pipe does not depend on; they are reported as
unsupported with that hint.
"""

from __future__ import annotations

import base64
import json
from typing import Any

from stages.decode.messages import PoseReading
from stages.decode.sources.base import CorruptImage, EncodedImage, ImagePayload, RawImage

FOXGLOVE_IMAGE = ("foxglove.CompressedImage", "foxglove.RawImage")
FOXGLOVE_POSE = ("foxglove.PoseInFrame",)


def supported_encoding(message_encoding: str) -> bool:
    return message_encoding == "json"


def _time_ns(obj: Any) -> int | None:
    if not isinstance(obj, dict):
        return None
    try:
        sec = int(obj.get("sec", 0))
        nsec = int(obj.get("nsec", obj.get("nanosec", 0)))
    except (TypeError, ValueError):
        return None
    if sec < 0 or (sec == 0 and nsec == 0):
        return None
    return sec * 1_000_000_000 + nsec


# RecursionError: JSON nested deeper than the parser's stack (hostile or damaged bytes) is a bad message too
_UNPARSED = (ValueError, TypeError, AttributeError, RecursionError)


def image_header_stamp(data: bytes | memoryview) -> int | None:
    try:
        return _time_ns(json.loads(bytes(data)).get("timestamp"))
    except _UNPARSED:
        return None


def image_payload(schema: str, data: bytes | memoryview) -> ImagePayload:
    try:
        msg = json.loads(bytes(data))
        pixels = base64.b64decode(msg.get("data", ""), validate=True)
    except _UNPARSED as err:
        return CorruptImage(f"{schema} JSON does not parse ({err})")
    if schema == "foxglove.CompressedImage":
        return EncodedImage(pixels, str(msg.get("format", "")).lower())
    try:
        return RawImage(
            width=int(msg["width"]),
            height=int(msg["height"]),
            encoding=str(msg["encoding"]).lower(),
            step=int(msg["step"]),
            is_bigendian=False,
            data=pixels,
        )
    except (KeyError, TypeError, ValueError) as err:
        return CorruptImage(f"{schema} is missing a field ({err})")


def pose(data: bytes | memoryview) -> PoseReading:
    """(x, y, z, qx, qy, qz, qw, timestamp) of a foxglove.PoseInFrame JSON message."""
    msg = json.loads(bytes(data))
    p = msg["pose"]["position"]
    q = msg["pose"]["orientation"]
    return (
        float(p["x"]), float(p["y"]), float(p.get("z", 0.0)),
        float(q["x"]), float(q["y"]), float(q["z"]), float(q["w"]),
        _time_ns(msg.get("timestamp")),
    )
