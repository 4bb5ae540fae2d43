"""Frame codecs: RGB as JPEG or PNG bytes, depth as 16-bit PNG in millimetres (lossless to 1 mm)."""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import UserError

DEPTH_SCALE = 1000.0  # stored units per metre
DEPTH_MAX_M = 65.535


def encode_rgb(rgb: np.ndarray, fmt: str, quality: int = 95) -> bytes:
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise UserError(f"unknown image format {fmt!r}; expected jpeg or png")
    if not ok:
        raise RuntimeError(f"could not encode a {rgb.shape} frame as {fmt}")
    return buf.tobytes()


def decode_rgb(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UserError("a stored frame is not a decodable image")
    return bgr[..., ::-1]


def encode_depth(depth_m: np.ndarray) -> bytes:
    scaled = np.clip(np.round(np.nan_to_num(depth_m, nan=0.0, posinf=DEPTH_MAX_M) * DEPTH_SCALE), 0, 65535)
    ok, buf = cv2.imencode(".png", scaled.astype(np.uint16), [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("could not encode a depth frame")
    return buf.tobytes()


def decode_depth(data: bytes) -> np.ndarray:
    raw = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None or raw.dtype != np.uint16:
        raise UserError("a stored depth frame is not a 16-bit PNG")
    return raw.astype(np.float32) / DEPTH_SCALE
