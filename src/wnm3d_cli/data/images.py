"""Frame codecs: RGB as JPEG or PNG bytes; depth as raw little-endian uint16 millimetres.

Depth is stored raw (H*W*2 bytes, compressed by the shard's zstd) rather than as PNG: encoding a
16-bit PNG costs more than rendering the frame, and the raw layout is trivial to read anywhere
(``numpy.frombuffer(b, "<u2").reshape(H, W) / 1000``).

Encoding runs once per collected frame, beside a renderer that costs ~150 us per 64x128 frame,
so the batch paths avoid every avoidable pass: frames rendered into `FrameBuffers` already sit in
BGR memory and are encoded as they are; other batches get one `cv2.cvtColor` over the whole batch
(a reversed-stride numpy copy costs as much as the JPEG encode); and depth goes
through one compiled float32 pass instead of `nan_to_num` + `round` + `clip` temporaries. Both give
exactly the bytes of the reference formulas (a reversed-channel copy; the numpy depth expression).
"""

from __future__ import annotations

import sys

import cv2
import numpy as np
from numba import njit

from ..errors import UserError

DEPTH_SCALE = 1000.0  # stored units per metre
DEPTH_MAX_M = 65.535


def _params(fmt: str, quality: int) -> tuple[str, list[int]]:
    if fmt == "jpeg":
        return ".jpg", [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if fmt == "png":
        return ".png", [cv2.IMWRITE_PNG_COMPRESSION, 3]
    raise UserError(f"unknown image format {fmt!r}; expected jpeg or png")


def _encode_bgr(bgr: np.ndarray, ext: str, params: list[int], fmt: str) -> np.ndarray:
    """The encoded bytes as the encoder's own uint8 buffer (no copy into a bytes object)."""
    ok, buf = cv2.imencode(ext, bgr, params)
    if not ok:
        raise RuntimeError(f"could not encode a {bgr.shape} frame as {fmt}")
    return buf


def encode_rgb(rgb: np.ndarray, fmt: str, quality: int = 95, *, bgr: bool = False) -> bytes:
    """Encoded bytes of one frame; `bgr=True` says the array is already in OpenCV's channel order."""
    ext, params = _params(fmt, quality)
    frame = rgb if bgr else np.ascontiguousarray(rgb[..., ::-1])
    return _encode_bgr(frame, ext, params, fmt).tobytes()


def encode_rgb_batch(rgb: np.ndarray, fmt: str, quality: int = 95) -> list[np.ndarray]:
    """Encode frames (N, H, W, 3) uint8; the same bytes as `encode_rgb` frame by frame, each as a
    1-D uint8 array (`bytes(a)` is the encoded frame), ready to be joined into one column buffer."""
    ext, params = _params(fmt, quality)
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3:
        raise ValueError(f"encode_rgb_batch expects (N, H, W, 3) frames, got shape {rgb.shape}")
    n, h, w, _ = rgb.shape
    if n == 0:
        return []
    if rgb.dtype == np.uint8 and rgb[..., ::-1].flags.c_contiguous:  # a view of BGR memory (FrameBuffers)
        bgr = rgb[..., ::-1]
    elif rgb.dtype == np.uint8 and h * n <= 32767:  # cvtColor swaps channels exactly; 2-D images only
        bgr = cv2.cvtColor(np.ascontiguousarray(rgb).reshape(n * h, w, 3), cv2.COLOR_RGB2BGR).reshape(n, h, w, 3)
    else:
        bgr = np.ascontiguousarray(rgb[..., ::-1])
    return [_encode_bgr(frame, ext, params, fmt) for frame in bgr]


def decode_rgb(data: bytes) -> np.ndarray:
    bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise UserError("a stored frame is not a decodable image")
    return bgr[..., ::-1]


def encode_depth(depth_m: np.ndarray) -> bytes:
    return depth_mm(depth_m).tobytes()


def encode_depth_batch(depth_m: np.ndarray) -> list[bytes]:
    """Encode depth frames (N, H, W) with one conversion for the whole batch."""
    return [frame.tobytes() for frame in depth_mm(depth_m)]


def depth_mm(depth_m: np.ndarray) -> np.ndarray:
    """Depth in metres -> stored '<u2' millimetres: NaN -> 0, +inf -> 65535, rounded half to even, clipped."""
    depth_m = np.asarray(depth_m)
    if depth_m.dtype == np.float32 and sys.byteorder == "little":
        out = np.empty(depth_m.shape, dtype="<u2")
        _depth_mm_f32(np.ascontiguousarray(depth_m).reshape(-1), out.reshape(-1))
        return out
    with np.errstate(over="ignore"):  # -inf becomes the most negative float, which overflows to -inf: 0
        scaled = np.nan_to_num(depth_m, nan=0.0, posinf=DEPTH_MAX_M) * DEPTH_SCALE
    return np.clip(np.round(scaled), 0, 65535).astype("<u2")


@njit(cache=True, nogil=True)
def _depth_mm_f32(depth, out):
    """The float32 reference conversion in one pass: x * 1000 in float32 (as nan_to_num(x) * 1000 gives
    for finite x; +inf stays inf, which clips to 65535 as 65.535 m * 1000 rounds to), rint, clip; NaN
    and -inf clip to 0."""
    scale = np.float32(DEPTH_SCALE)
    top = np.float32(65535.0)
    for i in range(depth.shape[0]):
        y = np.rint(depth[i] * scale)
        if not y >= 0:
            y = np.float32(0.0)
        elif y > top:
            y = top
        out[i] = np.uint16(y)


def decode_depth(data: bytes, shape: tuple[int, int]) -> np.ndarray:
    raw = np.frombuffer(data, dtype="<u2")
    if raw.size != shape[0] * shape[1]:
        raise UserError(f"a stored depth frame holds {raw.size} values, expected {shape[0]}x{shape[1]}")
    return raw.reshape(shape).astype(np.float32) / DEPTH_SCALE
