"""A CPU renderer of 3D Gaussian splats, so that GN-Bench's scenes render without CUDA.

GN-Bench draws its InteriorGS scenes with the CUDA rasterizer of 3D Gaussian Splatting (Kerbl
et al., 2023), and no CPU splat renderer exists on PyPI. This one follows the paper's forward
pass, written from its description:

- each Gaussian has a mean, a covariance ``R S Sᵀ Rᵀ`` (scales stored as logarithms, rotation as a
  w-x-y-z quaternion of any norm), an opacity stored as a logit, and a colour given by spherical
  harmonics up to degree 3, evaluated per view along the ray from the camera centre to the mean
  (plus 0.5, clamped at 0 from below, as 3DGS does);
- the covariance is projected with the local affine approximation of the perspective map (EWA):
  ``Σ' = J W Σ Wᵀ Jᵀ`` with 0.3 px² added to the diagonal (the low-pass filter 3DGS applies);
  as in 3DGS, the Jacobian is taken at a mean whose image-plane offset is clamped to 1.3 times the
  half field of view, which keeps it finite for means far outside the image;
- a Gaussian is kept when its view depth lies in (near, far] and its opacity reaches 1/255; it is
  binned into the 16x16-pixel tiles that its square of half-side ``ceil(3 sqrt(λmax(Σ')))`` px
  overlaps (3DGS's footprint: a tile outside that square never sees the Gaussian);
- per tile, Gaussians are composited front to back in view-depth order: a pixel takes
  ``α = min(0.99, o · exp(-½ dᵀ Σ'⁻¹ d))``, skips it below 1/255, and stops before the Gaussian that
  would drop its transmittance below 1e-4.

Output per view: colour over a background (white by default, GN-Bench's), the expected depth
``Σ wᵢ zᵢ / Σ wᵢ`` (zᵢ the view depth of a Gaussian's mean, wᵢ its compositing weight; ``inf``
where no Gaussian contributed at all) and the accumulated alpha ``1 - T``. The near plane is the
culling plane (GN-Bench's 0.01 m; the original 3DGS rasterizer culls at 0.2 m whatever its
projection says, gsplat at its near plane).

Cameras are pinholes with OpenCV axes (x right, y down, z forward) and square pixels; pixel (0, 0)
has its centre at image coordinate (0, 0), so the principal point is ((W-1)/2, (H-1)/2), as in 3DGS
and :meth:`~wnm3d_cli.sim.render.Camera.intrinsics`. The field of view is vertical, as GN-Bench
applies its "HFOV 70". Projection is parallel over Gaussians and compositing parallel over tiles;
the binning between them is a serial counting sort. Every pixel's sum runs in one fixed order
(view depth rounded to float32, as 3DGS sorts it, then Gaussian index), so output does not depend
on the thread count. numba's workqueue
threading layer (chosen below, as in render.py) runs one parallel kernel at a time: render from
one thread of a process.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numba
import numpy as np
from numba import njit, prange

from ..errors import UserError
from .geometry import focal_from_fov, fov_from_focal, pinhole_intrinsics

# the same choice as render.py: numba's default OpenMP layer would load a second libgomp beside
# torch's; an explicit NUMBA_THREADING_LAYER still wins
if numba.config.THREADING_LAYER == "default":
    numba.config.THREADING_LAYER = "workqueue"

TILE = 16
MIN_ALPHA = 1.0 / 255.0
MAX_ALPHA = 0.99
MIN_TRANSMITTANCE = 1e-4
DILATION_PX2 = 0.3
JACOBIAN_CLAMP = 1.3
EDGE_PX = 0.01  # how far past the exact 1/255 ellipse a tile row's span reaches, against rounding
SH_DEGREES = {1: 0, 4: 1, 9: 2, 16: 3}  # coefficients per channel -> degree

# real spherical-harmonics normalisation constants of bands 0..3 (the basis 3DGS uses)
_C0 = 0.28209479177387814
_C1 = 0.4886025119029199
_C2 = (1.0925484305920792, -1.0925484305920792, 0.31539156525252005, -1.0925484305920792, 0.5462742152960396)
_C3 = (-0.5900435899266435, 2.890611442640554, -0.4570457994644658, 0.3731763325901154, -0.4570457994644658,
       1.445305721320277, -0.5900435899266435)


@dataclass(frozen=True, eq=False)
class Splats:
    """Gaussians in their own (the scene file's) frame, stored as 3DGS files store them."""

    means: np.ndarray  # (N, 3) float32
    log_scales: np.ndarray  # (N, 3) float32
    quats: np.ndarray  # (N, 4) float32, w x y z, any non-zero norm
    opacity_logits: np.ndarray  # (N,) float32
    sh: np.ndarray  # (N, K, 3) float32, K = (degree + 1)², coefficient 0 the DC term

    def __post_init__(self) -> None:
        arrays = {}
        for name, shape in (("means", (3,)), ("log_scales", (3,)), ("quats", (4,)), ("opacity_logits", ())):
            arr = np.ascontiguousarray(getattr(self, name), dtype=np.float32)
            if arr.ndim != 1 + len(shape) or arr.shape[1:] != shape:
                raise UserError(f"splat {name} must have shape (N{''.join(', ' + str(s) for s in shape)}), got {arr.shape}")
            arrays[name] = arr
        sh = np.ascontiguousarray(self.sh, dtype=np.float32)
        if sh.ndim != 3 or sh.shape[1] not in SH_DEGREES or sh.shape[2] != 3:
            raise UserError(f"splat sh must have shape (N, 1|4|9|16, 3), got {sh.shape}")
        arrays["sh"] = sh
        if len({len(a) for a in arrays.values()}) != 1:
            raise UserError(f"splat arrays disagree on the number of Gaussians: {[len(a) for a in arrays.values()]}")
        if not all(np.isfinite(a).all() for a in arrays.values()):
            raise UserError("splat parameters must be finite")
        if len(arrays["quats"]) and not (np.einsum("ij,ij->i", arrays["quats"], arrays["quats"]) > 0).all():
            raise UserError("splat quaternions must be non-zero")
        for name, arr in arrays.items():
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return len(self.means)

    @property
    def degree(self) -> int:
        return SH_DEGREES[self.sh.shape[1]]


@dataclass(frozen=True)
class SplatCamera:
    """A pinhole with a vertical field of view (GN-Bench's "HFOV 70" is applied vertically)."""

    height: int
    width: int
    vfov_deg: float = 70.0
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self) -> None:
        if int(self.height) < 1 or int(self.width) < 1:
            raise UserError(f"camera resolution must be positive, got {self.height}x{self.width}")
        if not 0.0 < float(self.vfov_deg) < 180.0:
            raise UserError(f"vertical field of view must be in (0, 180) degrees, got {self.vfov_deg}")
        if not 0.0 < float(self.near) < float(self.far):
            raise UserError(f"camera planes must satisfy 0 < near < far, got {self.near}, {self.far}")

    @property
    def focal(self) -> float:
        return focal_from_fov(self.height, self.vfov_deg)

    @property
    def hfov_deg(self) -> float:
        return fov_from_focal(self.width, self.focal)

    def intrinsics(self) -> np.ndarray:
        """3x3 K, pixel (0, 0)'s centre at (0, 0): u = f X/Z + (W-1)/2."""
        return pinhole_intrinsics(self.focal, self.height, self.width)


@dataclass(frozen=True)
class SplatImages:
    rgb: np.ndarray  # (N, H, W, 3) float32: composited colour over the background (not clipped)
    depth: np.ndarray  # (N, H, W) float32 metres along the optical axis; inf where nothing contributed
    alpha: np.ndarray  # (N, H, W) float32 accumulated opacity, 1 - final transmittance
    visible: np.ndarray  # (N,) int64 Gaussians binned into at least one tile, per view (-1: not counted, gsplat)

    def rgb_uint8(self) -> np.ndarray:
        """GN-Bench's frames: colour clipped to [0, 1], times 255, truncated."""
        return (np.clip(self.rgb, 0.0, 1.0) * 255.0).astype(np.uint8)


def look_at(eyes, targets, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(N, 4, 4) world-to-camera matrices, OpenCV axes, of cameras at `eyes` facing `targets`."""
    eyes = np.atleast_2d(np.asarray(eyes, dtype=np.float64))
    targets = np.atleast_2d(np.asarray(targets, dtype=np.float64))
    if eyes.shape != targets.shape or eyes.shape[1:] != (3,):
        raise UserError(f"look_at needs eyes and targets of one shape (N, 3), got {eyes.shape} and {targets.shape}")
    forward = targets - eyes
    norm = np.linalg.norm(forward, axis=1, keepdims=True)
    right = np.cross(forward, np.asarray(up, dtype=np.float64))
    right_norm = np.linalg.norm(right, axis=1, keepdims=True)
    if not (np.isfinite(forward).all() and (norm > 1e-9).all() and (right_norm > 1e-9 * norm).all()):
        raise UserError("look_at needs finite eyes and targets, apart, and not along the up direction")
    forward /= norm
    right /= right_norm
    down = np.cross(forward, right)
    out = np.zeros((len(eyes), 4, 4))
    out[:, 0, :3], out[:, 1, :3], out[:, 2, :3] = right, down, forward
    out[:, :3, 3] = -np.einsum("nij,nj->ni", out[:, :3, :3], eyes)
    out[:, 3, 3] = 1.0
    return out


BACKENDS = ("auto", "numba", "gsplat")


def gsplat_available() -> bool:
    """gsplat is installed and a CUDA device is present (gsplat has no CPU path)."""
    try:
        import gsplat  # noqa: F401
        import torch
    except ImportError:
        return False
    return bool(torch.cuda.is_available())


def render_splats(splats: Splats, camera: SplatCamera, world_to_camera, background=(1.0, 1.0, 1.0),
                  backend: str = "numba") -> SplatImages:
    """Colour, expected depth and alpha of `splats` seen through rigid (N, 4, 4) world-to-camera matrices.

    ``backend``: "numba" (this module's CPU renderer), "gsplat" (gsplat's CUDA rasterizer), or
    "auto" (gsplat where :func:`gsplat_available`, else numba). The two agree up to float32
    rounding and gsplat's own sort order; numba's output does not depend on the thread count.
    """
    if backend not in BACKENDS:
        raise UserError(f"unknown splat backend {backend!r}; expected one of {', '.join(BACKENDS)}")
    if backend == "gsplat" or (backend == "auto" and gsplat_available()):
        if backend == "gsplat" and not gsplat_available():
            raise UserError("the gsplat backend needs gsplat installed and a CUDA device")
        return _render_gsplat(splats, camera, _checked_views(world_to_camera), _checked_background(background))
    return _render_numba(splats, camera, _checked_views(world_to_camera), _checked_background(background))


def _checked_views(world_to_camera) -> np.ndarray:
    views = np.asarray(world_to_camera, dtype=np.float64)
    if views.ndim == 2:
        views = views[None]
    if views.ndim != 3 or views.shape[1:] != (4, 4) or not np.isfinite(views).all():
        raise UserError(f"world_to_camera must be finite with shape (N, 4, 4), got {np.shape(world_to_camera)}")
    rotations = views[:, :3, :3]
    if not np.allclose(rotations @ rotations.transpose(0, 2, 1), np.eye(3), atol=1e-6) or (np.linalg.det(rotations) < 0).any():
        raise UserError("world_to_camera matrices must be rigid: a rotation (orthonormal, determinant 1) and a translation")
    return views


def _checked_background(background) -> np.ndarray:
    bg = np.asarray(background, dtype=np.float64)
    if bg.shape != (3,) or not np.isfinite(bg).all():
        raise UserError(f"background must be 3 finite numbers, got {background!r}")
    return bg


def _render_gsplat(splats: Splats, camera: SplatCamera, views: np.ndarray, bg: np.ndarray,
                   device: str = "cuda") -> SplatImages:
    """gsplat's ``rasterization`` with this module's conventions: log scales and opacity logits
    activated, the principal point moved by half a pixel (gsplat samples pixel (j, i) at
    (j + 0.5, i + 0.5), this module at (j, i)), expected depth set to inf where nothing contributed."""
    import gsplat
    import torch

    f32 = dict(device=torch.device(device), dtype=torch.float32)
    K = camera.intrinsics()
    K[0, 2] += 0.5
    K[1, 2] += 0.5
    colours, alphas, _ = gsplat.rasterization(
        means=torch.as_tensor(splats.means, **f32),
        quats=torch.as_tensor(splats.quats, **f32),
        scales=torch.as_tensor(np.exp(splats.log_scales), **f32),
        opacities=torch.sigmoid(torch.as_tensor(splats.opacity_logits, **f32)),
        colors=torch.as_tensor(splats.sh, **f32),
        viewmats=torch.as_tensor(views, **f32),
        Ks=torch.as_tensor(np.broadcast_to(K, (len(views), 3, 3)).copy(), **f32),
        width=int(camera.width), height=int(camera.height),
        near_plane=float(camera.near), far_plane=float(camera.far), eps2d=DILATION_PX2,
        sh_degree=splats.degree, backgrounds=torch.as_tensor(np.broadcast_to(bg, (len(views), 3)).copy(), **f32),
        render_mode="RGB+ED",
    )
    colours, alpha = colours.float().cpu().numpy(), alphas[..., 0].float().cpu().numpy()
    depth = np.where(alpha > 0, colours[..., 3], np.inf).astype(np.float32)
    return SplatImages(rgb=np.ascontiguousarray(colours[..., :3]), depth=depth, alpha=alpha,
                       visible=np.full(len(views), -1, dtype=np.int64))


def _render_numba(splats: Splats, camera: SplatCamera, views: np.ndarray, bg: np.ndarray) -> SplatImages:
    H, W, n = int(camera.height), int(camera.width), len(splats)
    tiles_x, tiles_y = -(-W // TILE), -(-H // TILE)
    rgb = np.empty((len(views), H, W, 3), dtype=np.float32)
    depth = np.empty((len(views), H, W), dtype=np.float32)
    alpha = np.empty((len(views), H, W), dtype=np.float32)
    visible = np.zeros(len(views), dtype=np.int64)
    params = np.empty((n, 11), dtype=np.float64)  # see _project
    rects = np.empty((n, 4), dtype=np.int64)
    f = camera.focal
    for k, view in enumerate(views):
        rot = np.ascontiguousarray(view[:3, :3])
        trans = np.ascontiguousarray(view[:3, 3])
        centre = -rot.T @ trans
        _project(splats.means, splats.log_scales, splats.quats, splats.opacity_logits, splats.sh, splats.degree,
                 rot, trans, centre, f, (W - 1) / 2.0, (H - 1) / 2.0, W, H, float(camera.near), float(camera.far),
                 tiles_x, tiles_y, params, rects)
        offsets, entries, visible[k] = _bin(params[:, 2], rects, tiles_x, tiles_x * tiles_y)
        _composite(offsets, entries, params, W, H, tiles_x, bg, rgb[k], depth[k], alpha[k])
    return SplatImages(rgb=rgb, depth=depth, alpha=alpha, visible=visible)


def read_splats(path) -> Splats:
    """The Gaussians of a 3DGS PLY file, plain or PlayCanvas-compressed (read with gsply)."""
    try:
        import gsply
    except ImportError:
        raise UserError("reading splat files needs gsply: pip install wnm3d[gnbench]") from None
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such splat file")
    try:
        data = gsply.plyread(path)
        if data.is_scales_linear or data.is_opacities_linear:
            data = data.normalize(inplace=False)  # gsply's name for linear -> log-scales / logits
        shn = np.asarray(data.shN, dtype=np.float32).reshape(len(data.means), -1, 3)
        splats = Splats(means=data.means, log_scales=data.scales, quats=data.quats, opacity_logits=data.opacities,
                        sh=np.concatenate([np.asarray(data.sh0, dtype=np.float32)[:, None, :], shn], axis=1))
    except UserError as exc:
        raise UserError(f"{path}: {exc}") from None
    except (ValueError, OSError, IndexError, KeyError, TypeError):
        raise UserError(f"{path}: not a readable Gaussian-splat PLY (truncated or another format)") from None
    if not len(splats):
        raise UserError(f"{path}: holds no Gaussians")
    return splats


# ----------------------------------------------------------------------------- kernels

@njit(cache=True)
def _sh_colour(sh, i, degree, x, y, z, c):
    """Colour channel c of Gaussian i along the unit direction (x, y, z)."""
    v = _C0 * sh[i, 0, c]
    if degree > 0:
        v += _C1 * (-y * sh[i, 1, c] + z * sh[i, 2, c] - x * sh[i, 3, c])
        if degree > 1:
            xx, yy, zz = x * x, y * y, z * z
            v += (_C2[0] * x * y * sh[i, 4, c] + _C2[1] * y * z * sh[i, 5, c]
                  + _C2[2] * (2.0 * zz - xx - yy) * sh[i, 6, c] + _C2[3] * x * z * sh[i, 7, c]
                  + _C2[4] * (xx - yy) * sh[i, 8, c])
            if degree > 2:
                v += (_C3[0] * y * (3.0 * xx - yy) * sh[i, 9, c] + _C3[1] * x * y * z * sh[i, 10, c]
                      + _C3[2] * y * (4.0 * zz - xx - yy) * sh[i, 11, c]
                      + _C3[3] * z * (2.0 * zz - 3.0 * xx - 3.0 * yy) * sh[i, 12, c]
                      + _C3[4] * x * (4.0 * zz - xx - yy) * sh[i, 13, c] + _C3[5] * z * (xx - yy) * sh[i, 14, c]
                      + _C3[6] * x * (xx - 3.0 * yy) * sh[i, 15, c])
    return max(v + 0.5, 0.0)


@njit(parallel=True, cache=True)
def _project(means, log_scales, quats, logits, sh, degree, rot, trans, centre, f, cx, cy, W, H, near, far,
             tiles_x, tiles_y, params, rects):
    """Screen-space parameters of every Gaussian; rects[i, 0] = -1 marks one that is culled.

    params[i]: u, v, view depth, conic (3), opacity, rgb (3), and the power below which its alpha
    is under 1/255; rects[i]: its tiles, x0, x1, y0, y1 inclusive."""
    lim_x = JACOBIAN_CLAMP * (0.5 * W / f)
    lim_y = JACOBIAN_CLAMP * (0.5 * H / f)
    min_logit = math.log(MIN_ALPHA / (1.0 - MIN_ALPHA))
    for i in prange(means.shape[0]):
        rects[i, 0] = -1
        mx, my, mz = np.float64(means[i, 0]), np.float64(means[i, 1]), np.float64(means[i, 2])
        tz = rot[2, 0] * mx + rot[2, 1] * my + rot[2, 2] * mz + trans[2]
        logit = np.float64(logits[i])
        if not (near < tz <= far) or logit < min_logit:
            continue
        tx = rot[0, 0] * mx + rot[0, 1] * my + rot[0, 2] * mz + trans[0]
        ty = rot[1, 0] * mx + rot[1, 1] * my + rot[1, 2] * mz + trans[1]
        inv_z = 1.0 / tz
        u = f * tx * inv_z + cx
        v = f * ty * inv_z + cy
        xc = min(max(tx * inv_z, -lim_x), lim_x)
        yc = min(max(ty * inv_z, -lim_y), lim_y)
        fz = f * inv_z
        s0, s1, s2 = np.float64(log_scales[i, 0]), np.float64(log_scales[i, 1]), np.float64(log_scales[i, 2])
        # a bound on the footprint before the covariance: the rows of T below have norms at most
        # fz sqrt(1 + xc²) and fz sqrt(1 + yc²), so λmax(Σ') <= fz² (1 + xc² + yc²) max(s)² + 0.3
        bound = 3.0 * math.sqrt(fz * fz * (1.0 + xc * xc + yc * yc) * math.exp(2.0 * max(s0, s1, s2)) + DILATION_PX2) + 1.0
        if u + bound < 0.0 or u - bound >= tiles_x * TILE or v + bound < 0.0 or v - bound >= tiles_y * TILE:
            continue  # (the tiles' extent, not the image's: the binning below keeps the same Gaussians)
        # Σ' = (T M)(T M)ᵀ + 0.3 I, with Σ = M Mᵀ, M = R diag(s), T = J W: the perspective Jacobian
        # at the (clamped) mean times the view rotation
        qw, qx, qy, qz = np.float64(quats[i, 0]), np.float64(quats[i, 1]), np.float64(quats[i, 2]), np.float64(quats[i, 3])
        qn = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        qw, qx, qy, qz = qw * qn, qx * qn, qy * qn, qz * qn
        r00, r01, r02 = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy - qw * qz), 2.0 * (qx * qz + qw * qy)
        r10, r11, r12 = 2.0 * (qx * qy + qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz - qw * qx)
        r20, r21, r22 = 2.0 * (qx * qz - qw * qy), 2.0 * (qy * qz + qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
        s0, s1, s2 = math.exp(s0), math.exp(s1), math.exp(s2)
        t00, t01, t02 = fz * (rot[0, 0] - xc * rot[2, 0]), fz * (rot[0, 1] - xc * rot[2, 1]), fz * (rot[0, 2] - xc * rot[2, 2])
        t10, t11, t12 = fz * (rot[1, 0] - yc * rot[2, 0]), fz * (rot[1, 1] - yc * rot[2, 1]), fz * (rot[1, 2] - yc * rot[2, 2])
        a00 = (t00 * r00 + t01 * r10 + t02 * r20) * s0
        a01 = (t00 * r01 + t01 * r11 + t02 * r21) * s1
        a02 = (t00 * r02 + t01 * r12 + t02 * r22) * s2
        a10 = (t10 * r00 + t11 * r10 + t12 * r20) * s0
        a11 = (t10 * r01 + t11 * r11 + t12 * r21) * s1
        a12 = (t10 * r02 + t11 * r12 + t12 * r22) * s2
        ca = a00 * a00 + a01 * a01 + a02 * a02 + DILATION_PX2
        cb = a00 * a10 + a01 * a11 + a02 * a12
        cc = a10 * a10 + a11 * a11 + a12 * a12 + DILATION_PX2
        det = ca * cc - cb * cb
        if not det > 0.0:
            continue
        mid = 0.5 * (ca + cc)
        radius = np.ceil(3.0 * math.sqrt(mid + math.sqrt(max(mid * mid - det, 0.0))))
        x0 = max(np.floor((u - radius) / TILE), 0.0)
        x1 = min(np.floor((u + radius) / TILE), tiles_x - 1.0)
        y0 = max(np.floor((v - radius) / TILE), 0.0)
        y1 = min(np.floor((v + radius) / TILE), tiles_y - 1.0)
        if x0 > x1 or y0 > y1:
            continue
        opacity = 1.0 / (1.0 + math.exp(-logit))
        dx, dy, dz = mx - centre[0], my - centre[1], mz - centre[2]
        dn = 1.0 / math.sqrt(dx * dx + dy * dy + dz * dz)
        p = params[i]
        p[0], p[1], p[2] = u, v, tz
        p[3], p[4], p[5] = cc / det, -cb / det, ca / det
        p[6] = opacity
        for c in range(3):
            p[7 + c] = _sh_colour(sh, i, degree, dx * dn, dy * dn, dz * dn, c)
        p[10] = math.log(MIN_ALPHA / opacity)  # alpha = o exp(power) < 1/255 below this power
        rects[i, 0], rects[i, 1], rects[i, 2], rects[i, 3] = int(x0), int(x1), int(y0), int(y1)


def _bin(depth, rects, tiles_x, n_tiles):
    """Per-tile lists of the kept Gaussians in depth order: offsets, entries, kept count.

    Depths are compared as float32, as 3DGS sorts them, with ties broken by index: one 64-bit key
    (the depth's bits above the index) sorts the same whatever the sort algorithm."""
    kept = np.flatnonzero(rects[:, 0] >= 0)
    keys = (depth[kept].astype(np.float32).view(np.uint32).astype(np.uint64) << np.uint64(32)) | kept.astype(np.uint64)
    order = (np.sort(keys) & np.uint64(0xFFFFFFFF)).astype(np.int64)
    offsets, entries = _tile_lists(order, np.ascontiguousarray(rects[order]), tiles_x, n_tiles)
    return offsets, entries, len(kept)


@njit(cache=True)
def _tile_lists(order, rects, tiles_x, n_tiles):
    """Counting sort of (tile, position) pairs: every tile's list keeps the order of `order` (rects in it too)."""
    offsets = np.zeros(n_tiles + 1, dtype=np.int64)
    for k in range(len(order)):
        for ty in range(rects[k, 2], rects[k, 3] + 1):
            for tx in range(rects[k, 0], rects[k, 1] + 1):
                offsets[ty * tiles_x + tx + 1] += 1
    for t in range(n_tiles):
        offsets[t + 1] += offsets[t]
    fill = offsets[:-1].copy()
    entries = np.empty(offsets[-1], dtype=np.int64)
    for k in range(len(order)):
        for ty in range(rects[k, 2], rects[k, 3] + 1):
            for tx in range(rects[k, 0], rects[k, 1] + 1):
                t = ty * tiles_x + tx
                entries[fill[t]] = order[k]
                fill[t] += 1
    return offsets, entries


@njit(parallel=True, cache=True)
def _composite(offsets, entries, params, W, H, tiles_x, bg, rgb, depth, alpha):
    """Front-to-back compositing of every tile's list into its pixels.

    A Gaussian visits, per row of the tile, only the span where its alpha can reach 1/255 (the
    chord of that ellipse); the pixels of the span still take the exact tests, so the result is
    that of visiting the whole tile. Along the span exp(power) is stepped by ratios (power is
    quadratic in x), one exp per row instead of one per pixel; the relative drift over a 16-pixel
    row is about 1e-15."""
    for tile in prange(len(offsets) - 1):
        ty = tile // tiles_x
        x0 = (tile - ty * tiles_x) * TILE
        y0 = ty * TILE
        x1 = min(x0 + TILE, W)
        y1 = min(y0 + TILE, H)
        nw = x1 - x0
        npix = nw * (y1 - y0)
        trans = np.ones(npix)
        acc = np.zeros((npix, 4))  # r, g, b, weighted depth
        done = np.zeros(npix, dtype=np.bool_)
        finished = 0
        for k in range(offsets[tile], offsets[tile + 1]):
            if finished == npix:
                break
            p = params[entries[k]]
            u, v, ca, cb, cc, floor_power = p[0], p[1], p[3], p[4], p[5], p[10]
            # -½ (ca dx² + 2 cb dx dy + cc dy²) >= floor_power: rows |dy| <= sqrt(-2 floor ca / det')
            # with det' = ca cc - cb² of the conic, and per row a chord in dx
            det = ca * cc - cb * cb
            reach_y = math.sqrt(max(-2.0 * floor_power * ca / det, 0.0)) + EDGE_PX
            py0 = max(float(y0), np.ceil(v - reach_y))
            py1 = min(float(y1 - 1), np.floor(v + reach_y))
            step2 = math.exp(-ca)  # exp(power) along a row: a ratio that changes by this factor per pixel
            for py in range(int(py0), int(py1) + 1):
                dy = v - py
                disc = cb * cb * dy * dy - ca * (cc * dy * dy + 2.0 * floor_power)
                if disc < 0.0:
                    continue
                half = math.sqrt(disc) / ca + EDGE_PX
                centre_dx = -cb * dy / ca
                px0 = max(float(x0), np.ceil(u - centre_dx - half))
                px1 = min(float(x1 - 1), np.floor(u - centre_dx + half))
                if px0 > px1:
                    continue
                row = (py - y0) * nw - x0
                dx = u - px0
                power = -0.5 * (ca * dx * dx + cc * dy * dy) - cb * dx * dy
                gauss = math.exp(power)
                ratio = math.exp(ca * dx - 0.5 * ca + cb * dy)  # exp(power(px + 1) - power(px))
                for px in range(int(px0), int(px1) + 1):
                    j = row + px
                    g = gauss
                    gauss *= ratio
                    ratio *= step2
                    if done[j] or g > 1.0:
                        continue
                    a = min(MAX_ALPHA, p[6] * g)
                    if a < MIN_ALPHA:
                        continue
                    after = trans[j] * (1.0 - a)
                    if after < MIN_TRANSMITTANCE:
                        done[j] = True
                        finished += 1
                        continue
                    w = a * trans[j]
                    acc[j, 0] += w * p[7]
                    acc[j, 1] += w * p[8]
                    acc[j, 2] += w * p[9]
                    acc[j, 3] += w * p[2]
                    trans[j] = after
        for py in range(y0, y1):
            for px in range(x0, x1):
                j = (py - y0) * nw + px - x0
                t = trans[j]
                for c in range(3):
                    rgb[py, px, c] = acc[j, c] + t * bg[c]
                alpha[py, px] = 1.0 - t
                depth[py, px] = acc[j, 3] / (1.0 - t) if t < 1.0 else np.inf
