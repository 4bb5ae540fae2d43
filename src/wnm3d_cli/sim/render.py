"""Egocentric RGB + depth for the `homes` benchmark: a batched voxel-column raycaster.

Scenes are 2.5-D (every cell is a solid column from the floor up to its height; walls reach the
ceiling), so one ray per image column suffices: a DDA walks the height raster front to back and
a per-column "y-buffer" (the lowest row still unpainted) turns each cell crossing into at most
one vertical face and one horizontal top. The ceiling is only ever occluded by full-height
walls, so it is painted once when the ray ends on a wall. Depth is exact pinhole depth (distance
along the optical axis), texturing is by world position with mip-mapped bilinear sampling, and
lighting is fixed in the world (face orientation, ambient occlusion), so a surface keeps its
brightness as the camera moves -- what optical flow and video models assume.

All frames of a call (any mix of scenes) go through one GIL-free numba kernel, split into
contiguous column ranges over a small thread pool. A pool with blocking hand-offs rather than
numba's parallel loop: on a small shared machine an OpenMP barrier's spinning threads cost
more than they save, and the pool leaves numba's process-wide threading layer alone. Output
depends only on the inputs (no RNG, no fast-math, each pixel written by exactly one job), so it
is bit-identical across runs, batch sizes and thread counts.
"""

from __future__ import annotations

import functools
import math
import os
import re
import threading
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Iterable, Sequence

import numba
import numpy as np
from numba import njit
from scipy import ndimage

from ..errors import UserError
from ..recipe import SimConfig
from .geometry import focal_from_fov, fov_from_focal, pinhole_intrinsics
from .scene import WALL_HEIGHT_M, Scene
from .textures import KIND_FURNITURE, LEVELS, SKIRTING_M, TEXTURE_LOG2, scene_materials, texture_bank

# Asking numba for its thread count launches its threading layer; the default picks OpenMP, which
# loads a second libgomp beside torch's and slows torch's CPU ops several-fold for the rest of the
# process (a policy rendering its own frames). Nothing here runs numba parallel loops, so the
# built-in workqueue layer costs nothing. An explicit NUMBA_THREADING_LAYER still wins.
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER = "workqueue"

_SKIRTING_RGB = np.array([222.0, 220.0, 214.0])
_SKIRTING_BGR = np.ascontiguousarray(_SKIRTING_RGB[::-1])
# kernel material columns (see _Pack.matf) with the red and blue entries of both colours exchanged
_BGR_MATERIAL_COLUMNS = [2, 1, 0, 5, 4, 3, 6, 7, 8]
# brightness of a vertical face by the direction its normal points: -x, +x, -y, +y
_FACE_SHADE = np.array([0.80, 0.95, 0.87, 1.0], dtype=np.float64)
_TOP_SHADE = 1.08  # furniture tops catch the ceiling light
_MIN_SKIP = 3  # a jump costs a few divisions: worth it from this radius up


@dataclass(frozen=True)
class Camera:
    """A level pinhole camera at a fixed height; square pixels, principal point at the centre."""

    height: int
    width: int
    hfov_deg: float = SimConfig.hfov_deg
    camera_height_m: float = SimConfig.camera_height_m

    def __post_init__(self) -> None:
        if int(self.height) < 1 or int(self.width) < 1:
            raise UserError(f"camera resolution must be positive, got {self.height}x{self.width}")
        if not (0.0 < float(self.hfov_deg) < 180.0):
            raise UserError(f"horizontal field of view must be in (0, 180) degrees, got {self.hfov_deg}")
        if not (0.0 < float(self.camera_height_m) < WALL_HEIGHT_M):
            raise UserError(f"camera height must be between the floor and the ceiling, got {self.camera_height_m}")

    @classmethod
    def from_recipe(cls, sim) -> "Camera":
        return cls(height=sim.height, width=sim.width, hfov_deg=sim.hfov_deg, camera_height_m=sim.camera_height_m)

    @property
    def focal(self) -> float:
        return focal_from_fov(self.width, self.hfov_deg)

    @property
    def vfov_deg(self) -> float:
        return fov_from_focal(self.height, self.focal)

    def intrinsics(self) -> np.ndarray:
        """3x3 K in the OpenCV convention (pixel (0, 0)'s centre at (0, 0)): u = fx X/Z + cx."""
        return pinhole_intrinsics(self.focal, self.height, self.width)

    def extrinsics(self, poses) -> np.ndarray:
        """(N, 4, 4) camera-to-world for poses (N, 3): OpenCV camera axes (x right, y down, z forward)."""
        poses = np.atleast_2d(np.asarray(poses, dtype=np.float64))
        c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
        out = np.zeros((len(poses), 4, 4))
        out[:, 0, 0], out[:, 1, 0] = s, -c  # camera x (right) in world
        out[:, 2, 1] = -1.0  # camera y (down)
        out[:, 0, 2], out[:, 1, 2] = c, s  # camera z (forward)
        out[:, 0, 3], out[:, 1, 3], out[:, 2, 3] = poses[:, 0], poses[:, 1], self.camera_height_m
        out[:, 3, 3] = 1.0
        return out


@dataclass(frozen=True)
class RenderOutput:
    rgb: np.ndarray  # (N, H, W, 3) uint8
    depth: np.ndarray  # (N, H, W) float32 metres along the optical axis
    poses: np.ndarray  # (N, 3) float64 (x, y, yaw) the frames were rendered at


class FrameBuffers:
    """Output arrays reused by consecutive render calls that consume each result before the next.

    Collection renders a trajectory, encodes it and renders the next one: fresh arrays of a
    trajectory's size (14 MB at 160x320) fault in page by page on every call, which costs 6-10 %
    of the rendering there. A RenderOutput drawn from these buffers is a view into them, valid
    until the next call that uses them.

    The colour memory is in OpenCV's BGR order (the kernel gets its materials with the channels
    swapped, so it writes the same values), and the RGB array of the output is its channel-reversed
    view: the JPEG encoder then takes the memory as it is instead of a channel-swap pass over every
    frame, a tenth of the encoding at 64x128."""

    def __init__(self) -> None:
        self._bgr = np.empty((0, 0, 0, 3), dtype=np.uint8)
        self._depth = np.empty((0, 0, 0), dtype=np.float32)

    def take(self, n: int, height: int, width: int) -> tuple[np.ndarray, np.ndarray]:
        """(bgr, depth) arrays for n frames."""
        held = self._bgr.shape[0] if self._bgr.shape[1:3] == (height, width) else 0
        if held < n or held == 0:
            frames = max(n, 2 * held)  # a longer trajectory: grow with room to spare
            self._bgr = np.empty((frames, height, width, 3), dtype=np.uint8)
            self._depth = np.empty((frames, height, width), dtype=np.float32)
        return self._bgr[:n], self._depth[:n]


_RESOLUTION = re.compile(r"^\s*(\d+)\s*[xX]\s*(\d+)\s*$")


def parse_resolution(text: str) -> tuple[int, int]:
    """``"64x128"`` -> (64, 128): height x width."""
    match = _RESOLUTION.match(str(text))
    if not match:
        raise UserError(f"resolution must look like HEIGHTxWIDTH (e.g. 64x128), got {text!r}")
    h, w = int(match.group(1)), int(match.group(2))
    if not (1 <= h <= 4096 and 1 <= w <= 4096):
        raise UserError(f"resolution {h}x{w} is out of range (1..4096 per side)")
    return h, w


# ----------------------------------------------------------------------------- packed scene tables

@dataclass(frozen=True)
class _Pack:
    """The rasters and materials of one or more scenes, concatenated for a single kernel launch."""

    heights: np.ndarray  # flat float32
    cells: np.ndarray  # flat int32 local material ids
    ao: np.ndarray  # flat float32
    skip: np.ndarray  # flat int32 empty-space skipping radius (cells)
    meta: np.ndarray  # (S, 7) int64: cell offset, rows, cols, material base, default wall, ceiling, default floor
    res: np.ndarray  # (S,) float64
    matf: np.ndarray  # (M, 9) float64: colour lo (3), (hi - lo) / 255 (3), texels/m, u offset, v offset
    matf_bgr: np.ndarray  # matf with the colours in blue, green, red order (rendering into BGR memory)
    mati: np.ndarray  # (M, 3) int32
    scenes: tuple[Scene, ...]  # keeps the scenes (and so their ids) alive while cached


@functools.lru_cache(maxsize=192)
def _skip_radius(scene: Scene) -> np.ndarray:
    """Per cell, the Chebyshev radius d such that every cell within d has the same material.

    A cell next to a different material (or the map edge) has d = 0; otherwise d is its
    chessboard distance to the nearest such boundary cell, and the whole (2d+1)-square around it
    shares its material (each boundary cell at distance d borders an interior one).
    """
    cell = scene_materials(scene).cell
    padded = np.pad(cell, 1, constant_values=-2)
    hi = ndimage.maximum_filter(padded, size=3)[1:-1, 1:-1]
    lo = ndimage.minimum_filter(padded, size=3)[1:-1, 1:-1]
    boundary = (hi != cell) | (lo != cell)
    radius = ndimage.distance_transform_cdt(~boundary, metric="chessboard").astype(np.int32)
    radius[cell < 0] = 0
    radius.setflags(write=False)
    return radius


def _build_pack(scenes: Sequence[Scene]) -> _Pack:
    heights, cells, ao, skip, meta, res, matf, mati = [], [], [], [], [], [], [], []
    cell_off = mat_off = 0
    for scene in scenes:
        mats = scene_materials(scene)
        rows, cols = scene.shape
        heights.append(np.ascontiguousarray(scene.height, dtype=np.float32).ravel())
        cells.append(mats.cell.ravel())
        ao.append(mats.ao.ravel())
        skip.append(_skip_radius(scene).ravel())
        meta.append([cell_off, rows, cols, mat_off, mats.default_wall, mats.ceiling, mats.default_floor])
        res.append(float(scene.resolution))
        matf.append(mats.floats)
        mati.append(mats.ints)
        cell_off += rows * cols
        mat_off += len(mats.floats)
    kernel_matf = _kernel_materials(np.concatenate(matf))
    return _Pack(
        heights=_frozen(np.concatenate(heights)),
        cells=_frozen(np.concatenate(cells)),
        ao=_frozen(np.concatenate(ao)),
        skip=_frozen(np.concatenate(skip)),
        meta=_frozen(np.asarray(meta, dtype=np.int64)),
        res=_frozen(np.asarray(res, dtype=np.float64)),
        matf=_frozen(kernel_matf),
        matf_bgr=_frozen(kernel_matf[:, _BGR_MATERIAL_COLUMNS]),
        mati=_frozen(np.concatenate(mati).astype(np.int32)),
        scenes=tuple(scenes),
    )


def _frozen(a: np.ndarray) -> np.ndarray:
    """A read-only contiguous view: one array type for the kernel, so it compiles once."""
    view = np.ascontiguousarray(a).view()
    view.setflags(write=False)
    return view


def _kernel_materials(floats: np.ndarray) -> np.ndarray:
    """(lo, hi, ...) -> (lo, (hi - lo) / 255, ...) so a pixel is lo + slope * texel."""
    out = np.array(floats, dtype=np.float64)
    out[:, 3:6] = (out[:, 3:6] - out[:, 0:3]) / 255.0
    return out


_PACKS: "OrderedDict[tuple[int, ...], _Pack]" = OrderedDict()
_PACKS_LOCK = threading.Lock()
_PACKS_KEEP = 8


def _pack_for(scenes: Sequence[Scene]) -> _Pack:
    """A cached pack: a rollout renders the same set of environments call after call."""
    key = tuple(id(s) for s in scenes)
    with _PACKS_LOCK:
        pack = _PACKS.get(key)
        if pack is not None:
            _PACKS.move_to_end(key)
            return pack
    pack = _build_pack(scenes)
    with _PACKS_LOCK:
        _PACKS[key] = pack
        while len(_PACKS) > _PACKS_KEEP:
            _PACKS.popitem(last=False)
    return pack


# ----------------------------------------------------------------------------- numba kernel

@njit(cache=True, fastmath=False)
def _row_at(v, H):
    """First pixel row whose centre (row + 0.5) lies at or below the projected row coordinate v."""
    if v <= 0.5:
        return 0
    if v >= H + 0.5:
        return H
    r = int(math.ceil(v - 0.5))
    if r < 0:
        return 0
    if r > H:
        return H
    return r


@njit(cache=True, fastmath=False)
def _level(footprint_texels):
    """Mip level whose texel best matches the pixel footprint (nearest in log2)."""
    s = footprint_texels * 1.4142135623730951
    lv = 0
    while s >= 2.0 and lv < LEVELS - 1:
        s *= 0.5
        lv += 1
    return lv


@njit(cache=True, fastmath=False)
def _sample(texels, offsets, tex, lv, tu, tv):
    """Bilinear, wrapping lookup at mip level lv; tu, tv in level-0 texels. Returns 0..255."""
    size = 1 << (TEXTURE_LOG2 - lv)
    mask = size - 1
    inv = 1.0 / (1 << lv)
    fu = tu * inv - 0.5
    fv = tv * inv - 0.5
    iu = math.floor(fu)
    iv = math.floor(fv)
    au = fu - iu
    av = fv - iv
    u0 = np.int64(iu) & mask
    v0 = np.int64(iv) & mask
    u1 = (u0 + 1) & mask
    v1 = (v0 + 1) & mask
    base = offsets[lv]
    r0 = base + v0 * size
    r1 = base + v1 * size
    top = texels[tex, r0 + u0] * (1.0 - au) + texels[tex, r0 + u1] * au
    bot = texels[tex, r1 + u0] * (1.0 - au) + texels[tex, r1 + u1] * au
    return top * (1.0 - av) + bot * av


@njit(cache=True, fastmath=False)
def _ao_at(ao, off, rows, cols, gx, gy):
    """Bilinear ambient-occlusion factor at cell coordinates (gx, gy)."""
    fx = gx - 0.5
    fy = gy - 0.5
    ix = math.floor(fx)
    iy = math.floor(fy)
    ax = fx - ix
    ay = fy - iy
    x0 = min(max(np.int64(ix), 0), cols - 1)
    y0 = min(max(np.int64(iy), 0), rows - 1)
    x1 = min(x0 + 1, cols - 1)
    y1 = min(y0 + 1, rows - 1)
    top = ao[off + y0 * cols + x0] * (1.0 - ax) + ao[off + y0 * cols + x1] * ax
    bot = ao[off + y1 * cols + x0] * (1.0 - ax) + ao[off + y1 * cols + x1] * ax
    return top * (1.0 - ay) + bot * ay


@njit(cache=True, fastmath=False)
def _put(rgb, depth, n, row, col, matf, m, val, shade, t):
    """Write one pixel: the material's two tones blended by the texel value, times the shade."""
    for c in range(3):
        x = (matf[m, c] + matf[m, 3 + c] * val) * shade
        if x > 255.0:
            x = 255.0
        rgb[n, row, col, c] = np.uint8(x + 0.5)
    depth[n, row, col] = t


@njit(cache=True, fastmath=False)
def _wall_shade(z, wall_h):
    """Ambient occlusion of a wall near the floor and the ceiling (cheap quadratic falloff)."""
    a = 1.0 - z * (1.0 / 0.35)
    b = 1.0 - (wall_h - z) * (1.0 / 0.45)
    s = 1.0
    if a > 0.0:
        s -= 0.32 * a * a
    if b > 0.0:
        s -= 0.22 * b * b
    return s


@njit(cache=True, fastmath=False)
def _column(n, col, heights, cells, ao, skip, meta, sres, frame_scene, poses, H, W, f, cx, cy, cam_h, wall_h,
            matf, mati, texels, offsets, face_shade, skirting, rgb, depth):
    s = frame_scene[n]
    off = meta[s, 0]
    rows = meta[s, 1]
    cols = meta[s, 2]
    mbase = meta[s, 3]
    res = sres[s]
    x0 = poses[n, 0]
    y0 = poses[n, 1]
    cs = math.cos(poses[n, 2])
    sn = math.sin(poses[n, 2])
    sx = (col + 0.5 - cx) / f
    # ray direction with unit forward component: the ray parameter t *is* the optical-axis depth
    dx = cs + sx * sn
    dy = sn - sx * cs
    dnorm = math.sqrt(dx * dx + dy * dy)
    gx = x0 / res
    gy = y0 / res
    ix = np.int64(math.floor(gx))
    iy = np.int64(math.floor(gy))
    inf = np.inf
    if dx > 0.0:
        stx, tdx, tmx = 1, res / dx, (ix + 1 - gx) * res / dx
    elif dx < 0.0:
        stx, tdx, tmx = -1, -res / dx, (gx - ix) * res / -dx
    else:
        stx, tdx, tmx = 0, inf, inf
    if dy > 0.0:
        sty, tdy, tmy = 1, res / dy, (iy + 1 - gy) * res / dy
    elif dy < 0.0:
        sty, tdy, tmy = -1, -res / dy, (gy - iy) * res / -dy
    else:
        sty, tdy, tmy = 0, inf, inf

    inside = 0 <= ix < cols and 0 <= iy < rows
    cur_idx = off + iy * cols + ix if inside else -1
    cur_h = np.float64(heights[cur_idx]) if inside else wall_h
    if cur_h >= cam_h or (inside and cells[cur_idx] < 0) or not inside:
        cur_h = 0.0  # camera inside a solid: look out of it as if standing on the floor
        cur_idx = -1
    wall_m = mbase + meta[s, 4]  # wall material of the room the ray is in (the room behind the face)
    ybot = H  # rows [ybot, H) are painted
    t_enter = 0.0
    horizon = cy + 0.5  # a floor row r is strictly below the horizon iff r + 0.5 > cy
    done = False
    for _ in range(rows + cols + 4):
        t_exit = tmx if tmx < tmy else tmy
        # the top of the current cell (seen from above) reaches new rows only if its far edge
        # projects at or above row ybot: cy + f dz / t_exit <= ybot - 0.5 (no division needed)
        if cur_h < cam_h and ybot > 0:
            dz = cam_h - cur_h
            if f * dz <= (ybot - horizon) * t_exit:
                r_far = _row_at(cy + f * dz / t_exit, H)
                lm = cells[cur_idx] if cur_idx >= 0 else meta[s, 6]
                cur_m = mbase + lm
                tex = mati[cur_m, 0]
                top = mati[cur_m, 1] == KIND_FURNITURE
                scale = matf[cur_m, 6]
                ou = matf[cur_m, 7]
                ov = matf[cur_m, 8]
                k_fp = scale / f * math.sqrt(dnorm / dz)
                for row in range(ybot - 1, r_far - 1, -1):
                    t = f * dz / (row + 0.5 - cy)
                    wx = x0 + t * dx
                    wy = y0 + t * dy
                    val = _sample(texels, offsets, tex, _level(t * math.sqrt(t) * k_fp), wx * scale + ou, wy * scale + ov)
                    shade = _TOP_SHADE if top else _ao_at(ao, off, rows, cols, wx / res, wy / res)
                    _put(rgb, depth, n, row, col, matf, cur_m, val, shade, t)
                ybot = r_far
        # step into the next cell
        if tmx < tmy:
            ix += stx
            t_enter = tmx
            tmx += tdx
            x_face = True
        else:
            iy += sty
            t_enter = tmy
            tmy += tdy
            x_face = False
        if t_enter < 1e-6:
            t_enter = 1e-6
        if 0 <= ix < cols and 0 <= iy < rows:
            idx = off + iy * cols + ix
            h = np.float64(heights[idx])
        else:
            idx = -1
            h = wall_h
        if h == cur_h and h < wall_h - 1e-4:  # the common case: more of the same floor
            cur_idx = idx
            d = skip[idx]
            if d >= _MIN_SKIP:
                # every cell within Chebyshev distance d has this cell's material: jump to just
                # before the ray leaves that square, advancing both axes to one cut time
                if dx > 0.0:
                    tx_out = ((ix + d + 1) * res - x0) / dx
                elif dx < 0.0:
                    tx_out = ((ix - d) * res - x0) / dx
                else:
                    tx_out = inf
                if dy > 0.0:
                    ty_out = ((iy + d + 1) * res - y0) / dy
                elif dy < 0.0:
                    ty_out = ((iy - d) * res - y0) / dy
                else:
                    ty_out = inf
                cut = (tx_out if tx_out < ty_out else ty_out) - 1e-6
                if tmx < cut:
                    k = np.int64((cut - tmx) / tdx) + 1
                    ix += stx * k
                    tmx += k * tdx
                if tmy < cut:
                    k = np.int64((cut - tmy) / tdy) + 1
                    iy += sty * k
                    tmy += k * tdy
                cur_idx = off + iy * cols + ix
            continue
        lm = cells[idx] if idx >= 0 else -1
        is_wall = lm < 0 or h >= wall_h - 1e-4
        if is_wall:
            h = wall_h
            if cur_idx >= 0:
                wm = mati[mbase + cells[cur_idx], 2]
                if wm >= 0:
                    wall_m = mbase + wm
        if h > cur_h and ybot > 0:
            r_top = _row_at(cy - f * (h - cam_h) / t_enter, H)
            if r_top < ybot:
                fm = wall_m if is_wall else mbase + lm
                tex = mati[fm, 0]
                scale = matf[fm, 6]
                ov = matf[fm, 8]
                if x_face:
                    normal = 0 if stx > 0 else 1
                    along = y0 + t_enter * dy
                    obl = dnorm / max(abs(dx), 1e-9)
                else:
                    normal = 2 if sty > 0 else 3
                    along = x0 + t_enter * dx
                    obl = dnorm / max(abs(dy), 1e-9)
                if obl > 16.0:
                    obl = 16.0
                lv = _level(t_enter / f * math.sqrt(obl) * scale)
                tu = along * scale + matf[fm, 7]
                base_shade = face_shade[normal]
                dzdr = t_enter / f  # metres of height per pixel row on this face
                z = cam_h + (cy - ybot + 0.5) * dzdr  # height seen by row ybot - 1
                # u is constant down a face column: resolve its texels and weight once
                size = 1 << (TEXTURE_LOG2 - lv)
                mask = size - 1
                inv = 1.0 / (1 << lv)
                fu = tu * inv - 0.5
                iu = math.floor(fu)
                au = fu - iu
                u0 = np.int64(iu) & mask
                u1 = (u0 + 1) & mask
                tbase = offsets[lv]
                tv = (z * scale + ov) * inv - 0.5
                dtv = dzdr * scale * inv
                for row in range(ybot - 1, r_top - 1, -1):
                    if is_wall:
                        shade = base_shade * _wall_shade(z, wall_h)
                        if z < SKIRTING_M:
                            edge = 0.82 if z > SKIRTING_M - 0.012 else 1.0
                            for c in range(3):
                                x = skirting[c] * shade * edge
                                rgb[n, row, col, c] = np.uint8(min(max(x, 0.0), 255.0) + 0.5)
                            depth[n, row, col] = t_enter
                            z += dzdr
                            tv += dtv
                            continue
                    else:  # furniture: milder orientation shading keeps the named colour readable
                        a = 1.0 - z * 10.0
                        shade = 0.5 + 0.5 * base_shade
                        if a > 0.0:
                            shade *= 1.0 - 0.3 * a * a
                    iv = math.floor(tv)
                    av = tv - iv
                    v0 = np.int64(iv) & mask
                    r0 = tbase + v0 * size
                    r1 = tbase + ((v0 + 1) & mask) * size
                    top_ = texels[tex, r0 + u0] * (1.0 - au) + texels[tex, r0 + u1] * au
                    bot_ = texels[tex, r1 + u0] * (1.0 - au) + texels[tex, r1 + u1] * au
                    _put(rgb, depth, n, row, col, matf, fm, top_ + (bot_ - top_) * av, shade, t_enter)
                    z += dzdr
                    tv += dtv
                ybot = r_top
        if is_wall:
            # the ceiling, visible above everything shorter than the walls, up to this wall
            r_c = _row_at(cy - f * (wall_h - cam_h) / t_enter, H)
            if r_c > ybot:
                r_c = ybot
            if r_c > 0:
                cm = mbase + meta[s, 5]
                tex = mati[cm, 0]
                scale = matf[cm, 6]
                ou = matf[cm, 7]
                ov = matf[cm, 8]
                dz = wall_h - cam_h
                k_fp = scale / f * math.sqrt(dnorm / dz)
                for row in range(r_c):
                    t = f * dz / (cy - row - 0.5)
                    wx = x0 + t * dx
                    wy = y0 + t * dy
                    val = _sample(texels, offsets, tex, _level(t * math.sqrt(t) * k_fp), wx * scale + ou, wy * scale + ov)
                    shade = 0.55 + 0.45 * _ao_at(ao, off, rows, cols, wx / res, wy / res)
                    _put(rgb, depth, n, row, col, matf, cm, val, shade, t)
            done = True
            break
        cur_h = h
        cur_idx = idx
    if not done:
        for row in range(ybot):
            for c in range(3):
                rgb[n, row, col, c] = 0
            depth[n, row, col] = t_enter


@njit(cache=True, nogil=True, fastmath=False)
def _render_jobs(start, stop, heights, cells, ao, skip, meta, sres, frame_scene, poses, H, W, f, cx, cy, cam_h, wall_h,
                 matf, mati, texels, offsets, face_shade, skirting, rgb, depth):
    """Columns start..stop-1 of the batch (job = frame * W + column); runs without the GIL."""
    for job in range(start, stop):
        n = job // W
        col = job - n * W
        _column(n, col, heights, cells, ao, skip, meta, sres, frame_scene, poses, H, W, f, cx, cy, cam_h, wall_h,
                matf, mati, texels, offsets, face_shade, skirting, rgb, depth)


_POOL: ThreadPoolExecutor | None = None
_POOL_KEY: tuple[int, int] = (0, 0)
_POOL_LOCK = threading.Lock()
_MIN_COLUMNS_PER_PIECE = 256  # below this a thread hand-off costs more than it saves
_PIECES_PER_THREAD = 2  # more pieces than threads: a descheduled thread's share is picked up by the others


def _pool(threads: int) -> ThreadPoolExecutor:
    """The render worker threads (recreated after a fork, whose child inherits no threads)."""
    global _POOL, _POOL_KEY
    key = (os.getpid(), threads)
    with _POOL_LOCK:
        if _POOL is None or _POOL_KEY != key:
            if _POOL is not None and _POOL_KEY[0] == key[0]:
                _POOL.shutdown(wait=False)
            _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="wnm3d-render")
            _POOL_KEY = key
        return _POOL


def render_threads() -> int:
    """Threads a render call uses: numba's thread count (NUMBA_NUM_THREADS, numba.set_num_threads)."""
    return int(numba.get_num_threads())


def _run_jobs(total: int, args: tuple) -> None:
    threads = min(render_threads(), max(1, total // _MIN_COLUMNS_PER_PIECE))
    if threads <= 1:
        _render_jobs(0, total, *args)
        return
    pieces = min(threads * _PIECES_PER_THREAD, max(1, total // _MIN_COLUMNS_PER_PIECE))
    bounds = [total * k // pieces for k in range(pieces + 1)]
    futures = [_pool(threads).submit(_render_jobs, bounds[k], bounds[k + 1], *args) for k in range(pieces)]
    for fut in futures:
        fut.result()


# ----------------------------------------------------------------------------- public API

def _as_poses(poses) -> np.ndarray:
    arr = np.array(poses, dtype=np.float64)  # a fresh writable copy: one array type for the kernel
    if arr.ndim == 1:
        arr = arr.reshape(1, -1)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise UserError(f"poses must have shape (N, 3) as (x, y, yaw), got {np.shape(poses)}")
    if not np.all(np.isfinite(arr)) or np.abs(arr[:, :2]).max(initial=0.0) > 1e6:
        raise UserError("poses must be finite, with |x|, |y| <= 1e6 m")
    return np.ascontiguousarray(arr)


def _launch(pack: _Pack, frame_scene: np.ndarray, poses: np.ndarray, camera: Camera,
            buffers: FrameBuffers | None = None) -> RenderOutput:
    n = len(poses)
    H, W = int(camera.height), int(camera.width)
    if buffers is None:
        colour = rgb = np.empty((n, H, W, 3), dtype=np.uint8)
        depth = np.empty((n, H, W), dtype=np.float32)
        matf, skirting = pack.matf, _SKIRTING_RGB
    else:  # BGR memory: the same kernel writes each channel's value into the swapped slot
        colour, depth = buffers.take(n, H, W)
        rgb = colour[..., ::-1]
        matf, skirting = pack.matf_bgr, _SKIRTING_BGR
    if n:
        bank = texture_bank()
        args = (
            pack.heights, pack.cells, pack.ao, pack.skip, pack.meta, pack.res, frame_scene, poses,
            np.int64(H), np.int64(W), float(camera.focal), 0.5 * W, 0.5 * H,
            float(camera.camera_height_m), float(WALL_HEIGHT_M),
            matf, pack.mati, bank.texels, bank.offsets, _FACE_SHADE, skirting, colour, depth,
        )
        _run_jobs(n * W, args)
    return RenderOutput(rgb=rgb, depth=depth, poses=poses.copy())


class Renderer:
    """Renders batches of poses in one scene. Cheap to construct; scene tables are cached."""

    def __init__(self, scene: Scene, camera: Camera):
        self.scene = scene
        self.camera = camera

    def render(self, poses, buffers: FrameBuffers | None = None) -> RenderOutput:
        """Frames at `poses`; with `buffers`, written into (and valid until the next use of) them."""
        poses = _as_poses(poses)
        pack = _pack_for([self.scene])
        return _launch(pack, np.zeros(len(poses), dtype=np.int64), poses, self.camera, buffers)


def render_many(scenes_and_poses: Iterable[tuple[Scene, np.ndarray]], camera: Camera) -> list[RenderOutput]:
    """Many environments in one kernel launch: one RenderOutput per (scene, poses) pair."""
    items = [(scene, _as_poses(poses)) for scene, poses in scenes_and_poses]
    if not items:
        return []
    distinct: dict[int, int] = {}
    order: list[Scene] = []
    for scene, _ in items:
        if id(scene) not in distinct:
            distinct[id(scene)] = len(order)
            order.append(scene)
    pack = _pack_for(order)
    poses = np.ascontiguousarray(np.concatenate([p for _, p in items]))
    frame_scene = np.concatenate([np.full(len(p), distinct[id(s)], dtype=np.int64) for s, p in items])
    out = _launch(pack, frame_scene, poses, camera)
    results, start = [], 0
    for _, p in items:
        stop = start + len(p)
        results.append(RenderOutput(rgb=out.rgb[start:stop], depth=out.depth[start:stop], poses=out.poses[start:stop]))
        start = stop
    return results


def render_views(scene: Scene, poses, camera: Camera) -> RenderOutput:
    """Shorthand for ``Renderer(scene, camera).render(poses)``."""
    return Renderer(scene, camera).render(poses)
