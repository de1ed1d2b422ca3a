"""Image payload -> centre crop -> resize -> JPEG bytes, with OpenCV.

Pipeline per kept frame:

* JPEG: if the output is at least 2x smaller than the crop in both axes,
  libjpeg decodes straight to 1/2, 1/4 or 1/8 scale (``IMREAD_REDUCED_*``,
  several times faster than a full decode); then centre crop, area resize,
  encode. A JPEG that already has the output size and needs no crop is kept
  byte for byte (after a cheap validity check), so re-decoding a decode
  output (a processed folder, a RECON file written from frames) is lossless.
* PNG / WebP: full decode, crop, resize, encode. Other formats are refused:
  every image's size is read from its header first, and one declaring more
  than ``max_image_megapixels`` is refused before a pixel is allocated.
* Raw ``sensor_msgs/Image``: crop the buffer view first, convert to BGR,
  resize, encode.

Stored JPEGs are always 3-channel (mono sources are replicated), so
consumers can decode every row the same way.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from stages.decode.config import DecodeConfig
from stages.decode.messages import (
    CorruptImageError,
    OversizedImageError,
    UnsupportedEncodingError,
    encoded_kind,
    jpeg_info,
    png_size,
    webp_size,
    raw_to_array,
    raw_to_bgr,
)
from stages.decode.sources.base import CorruptImage, EncodedImage, ImagePayload, RawImage

_REDUCED = ((8, cv2.IMREAD_REDUCED_COLOR_8), (4, cv2.IMREAD_REDUCED_COLOR_4), (2, cv2.IMREAD_REDUCED_COLOR_2))
_COLOR = cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION


@dataclass(frozen=True)
class ProcessedImage:
    jpeg: bytes
    width: int
    height: int
    orig_width: int
    orig_height: int


def crop_box(width: int, height: int, aspect: float | None) -> tuple[int, int, int, int]:
    """(x0, y0, w, h) of the largest centred box with ``aspect`` = w/h (the whole image if None)."""
    if aspect is None:
        return 0, 0, width, height
    if width > height * aspect:
        cw = max(1, min(width, int(round(height * aspect))))
        ch = height
    else:
        cw = width
        ch = max(1, min(height, int(round(width / aspect))))
    return (width - cw) // 2, (height - ch) // 2, cw, ch


class ImageProcessor:
    """Turns payloads into output JPEGs per a :class:`DecodeConfig`."""

    def __init__(self, config: DecodeConfig) -> None:
        self.aspect = config.crop_aspect
        self.size = (config.image_width, config.image_height)
        self.params = [int(cv2.IMWRITE_JPEG_QUALITY), int(config.jpeg_quality)]
        self.passthrough = config.jpeg_passthrough
        self.fast = config.fast_jpeg_downscale
        self.max_pixels = int(config.max_image_megapixels * 1e6)
        #: images actually decoded to pixels (for tests and the benchmark)
        self.decoded = 0
        #: raw images in 16UC1, the encoding ROS gives depth images (REP 118), decoded as grey
        self.depth_encoded = 0

    # -- public --------------------------------------------------------------
    def process(self, payload: ImagePayload) -> ProcessedImage:
        """Raise :class:`CorruptImageError` (with a reason) for a payload that gives no pixels."""
        if isinstance(payload, CorruptImage):
            raise CorruptImageError(payload.reason)
        if isinstance(payload, RawImage):
            return self._raw(payload)
        if isinstance(payload, EncodedImage):
            return self._encoded(payload)
        raise CorruptImageError(f"unknown payload {type(payload).__name__}")

    # -- internals -----------------------------------------------------------
    def _refuse_oversized(self, w: int, h: int) -> None:
        """Checked on the header's declared size, before any pixel is allocated."""
        if w * h > self.max_pixels:
            raise OversizedImageError(
                f"the image declares {w}x{h} pixels ({w * h / 1e6:.0f} MP), more than decode.max_image_megapixels = "
                f"{self.max_pixels / 1e6:g}; raise it if such images are real"
            )

    def _finish(self, img: np.ndarray, orig_w: int, orig_h: int, cropped: bool = False) -> ProcessedImage:
        if not cropped:
            x0, y0, cw, ch = crop_box(img.shape[1], img.shape[0], self.aspect)
            if (cw, ch) != (img.shape[1], img.shape[0]):
                img = img[y0 : y0 + ch, x0 : x0 + cw]
        tw, th = self.size
        if (img.shape[1], img.shape[0]) != (tw, th):
            shrinking = img.shape[1] >= tw and img.shape[0] >= th
            img = cv2.resize(img, (tw, th), interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR)
        ok, buf = cv2.imencode(".jpg", img, self.params)
        if not ok:  # pragma: no cover - cv2 encodes any uint8 BGR array
            raise CorruptImageError("JPEG encoding failed")
        return ProcessedImage(buf.tobytes(), tw, th, orig_w, orig_h)

    def _raw(self, payload: RawImage) -> ProcessedImage:
        arr = raw_to_array(payload)  # validates sizes and encoding
        h, w = arr.shape[0], arr.shape[1]
        self._refuse_oversized(w, h)
        box = crop_box(w, h, self.aspect)
        self.decoded += 1
        if payload.encoding.lower() == "16uc1":
            self.depth_encoded += 1
        img = raw_to_bgr(payload, crop=box)
        return self._finish(img, w, h, cropped=True)

    def _encoded(self, payload: EncodedImage) -> ProcessedImage:
        data = payload.data
        if len(data) == 0:
            raise CorruptImageError("image payload is empty")
        kind = encoded_kind(payload)
        buf = np.frombuffer(data, dtype=np.uint8)
        tw, th = self.size
        if kind in ("png", "webp"):
            size = (png_size if kind == "png" else webp_size)(data)
            if size is None:
                raise CorruptImageError(f"{kind.upper()} header gives no image size")
            self._refuse_oversized(*size)
        if kind == "jpeg":
            info = jpeg_info(data)
            if info is None:  # libjpeg would find a size we could not check
                raise CorruptImageError("JPEG header gives no image size")
            w, h, comps = info
            self._refuse_oversized(w, h)
            x0, y0, cw, ch = crop_box(w, h, self.aspect)
            if self.passthrough and comps == 3 and (w, h) == (tw, th) and (cw, ch) == (w, h):
                if cv2.imdecode(buf, cv2.IMREAD_REDUCED_COLOR_8 | cv2.IMREAD_IGNORE_ORIENTATION) is None:
                    raise CorruptImageError("JPEG data does not decode")
                self.decoded += 1
                return ProcessedImage(bytes(data), w, h, w, h)
            if self.fast:
                for factor, flag in _REDUCED:
                    if cw // factor >= tw and ch // factor >= th:
                        img = cv2.imdecode(buf, flag | cv2.IMREAD_IGNORE_ORIENTATION)
                        if img is None:
                            raise CorruptImageError("JPEG data does not decode")
                        self.decoded += 1
                        return self._finish(img, w, h)
        if kind == "unknown":  # only formats whose header size is checked above are decoded
            if "compresseddepth" in payload.format:
                # image_transport's depth codec: a 12-byte quantisation header, then PNG or RVL of depth values
                raise UnsupportedEncodingError(
                    f"the images are {payload.format!r}, image_transport's depth-camera codec, not a camera "
                    f"image; set decode.image_topic to the colour camera's topic"
                )
            raise CorruptImageError(f"{payload.format or 'image'} data is not JPEG, PNG or WebP")
        img = cv2.imdecode(buf, _COLOR)
        if img is None:
            raise CorruptImageError(f"{kind} data does not decode")
        self.decoded += 1
        return self._finish(img, img.shape[1], img.shape[0])
