"""Frame codecs: RGB as JPEG or PNG bytes; depth as raw little-endian uint16 millimetres.

Depth is stored raw (H*W*2 bytes, compressed by the shard's zstd) rather than as PNG: encoding a
16-bit PNG costs more than rendering the frame, and the raw layout is trivial to read anywhere
(``numpy.frombuffer(b, "<u2").reshape(H, W) / 1000``).
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import UserError

DEPTH_SCALE = 1000.0  # stored units per metre
DEPTH_MAX_M = 65.535


def encode_rgb(rgb: np.ndarray, fmt: str, quality: int = 95, *, bgr: bool = False) -> bytes:
    """Encoded bytes of one frame; `bgr=True` says the array is already in OpenCV's channel order."""
    bgr = rgb if bgr else np.ascontiguousarray(rgb[..., ::-1])
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise UserError(f"unknown image format {fmt!r}; expected jpeg or png")
    if not ok:
        raise RuntimeError(f"could not encode a {rgb.shape} frame as {fmt}")
    return buf.tobytes()


def encode_rgb_batch(rgb: np.ndarray, fmt: str, quality: int = 95) -> list[bytes]:
    """Encode frames (N, H, W, 3) with one RGB->BGR conversion for the whole batch (same bytes as one by one)."""
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    return [encode_rgb(frame, fmt, quality, bgr=True) for frame in bgr]


def decode_rgb(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UserError("a stored frame is not a decodable image")
    return bgr[..., ::-1]


def encode_depth(depth_m: np.ndarray) -> bytes:
    return _depth_mm(depth_m).tobytes()


def encode_depth_batch(depth_m: np.ndarray) -> list[bytes]:
    """Encode depth frames (N, H, W) with one conversion for the whole batch."""
    return [frame.tobytes() for frame in _depth_mm(depth_m)]


def _depth_mm(depth_m: np.ndarray) -> np.ndarray:
    scaled = np.clip(np.round(np.nan_to_num(depth_m, nan=0.0, posinf=DEPTH_MAX_M) * DEPTH_SCALE), 0, 65535)
    return scaled.astype("<u2")


def decode_depth(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    raw = np.frombuffer(data, dtype="<u2")
    if raw.size != shape[0] * shape[1]:
        raise UserError(f"a stored depth frame holds {raw.size} values, expected {shape[0]}x{shape[1]}")
    return raw.reshape(shape).astype(np.float32) / DEPTH_SCALE
