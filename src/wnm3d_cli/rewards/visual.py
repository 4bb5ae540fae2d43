"""Base future-view quality R_vision-base = D_deg * Q_v (paper Appendix A.5, "Visual Reward").

Q_v = 0.60 S_Pyr-SSIM + 0.25 (1 - E_charb) + 0.15 (1 - E_temp) compares the generated future frames
with the simulator's reference frames at 64x128. S_Pyr-SSIM is the arithmetic mean of per-frame
SSIM over four 2x2-average-pooled scales -- deliberately not the multiplicative MS-SSIM index.
The degradation factor D_deg exists because a similarity score alone can be gamed by blurry,
frozen, copied or flickering videos; its rules are checked on the raw values (non-finite, out of
range) and then on the clipped 64x128 frames, and the smallest applicable factor wins.

Every temporal statistic (motion magnitude M, frame-mean intensity change) is taken over the T
evaluated future frames; the target-prefix frame enters only the prefix-copying rule.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..recipe import Recipe, VisualRewardConfig
from .record import RewardRecord


def as_unit(frames) -> np.ndarray:
    """Frames as float64: uint8 are divided by 255, floats are taken as [0, 1] values unchanged."""
    a = np.asarray(frames)
    if a.dtype == np.uint8:
        return a.astype(np.float64) / 255.0
    return a.astype(np.float64)


def resize_frames(frames: np.ndarray, height: int, width: int) -> np.ndarray:
    """Bilinear resize with antialiasing of float frames (..., H, W, 3); identity at the target size."""
    frames = np.asarray(frames, dtype=np.float64)
    if frames.shape[-3:-1] == (height, width):
        return frames
    import torch

    lead = frames.shape[:-3]
    flat = torch.from_numpy(np.ascontiguousarray(frames.reshape((-1,) + frames.shape[-3:]))).permute(0, 3, 1, 2)
    out = torch.nn.functional.interpolate(flat, size=(height, width), mode="bilinear", antialias=True, align_corners=False)
    return out.permute(0, 2, 3, 1).numpy().reshape(lead + (height, width, frames.shape[-1]))


def avg_pool2(frames: np.ndarray) -> np.ndarray:
    """2x2 average pooling with stride 2 over the (H, W) axes of (N, H, W, C); odd edges are dropped."""
    n, h, w, c = frames.shape
    h2, w2 = h // 2, w // 2
    return frames[:, : 2 * h2, : 2 * w2].reshape(n, h2, 2, w2, 2, c).mean(axis=(2, 4))


def ssim(a: np.ndarray, b: np.ndarray, cfg: VisualRewardConfig) -> np.ndarray:
    """Per-image SSIM (N,) of (N, H, W, C) images in [0, 1]: Gaussian window, reflected borders, channel mean."""
    k = cfg.ssim_window | 1

    def blur(x):
        return np.stack([cv2.GaussianBlur(f, (k, k), cfg.ssim_sigma, borderType=cv2.BORDER_REFLECT) for f in x])

    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    c1, c2 = cfg.ssim_k1**2, cfg.ssim_k2**2
    mu_a, mu_b = blur(a), blur(b)
    var_a = blur(a * a) - mu_a**2
    var_b = blur(b * b) - mu_b**2
    cov = blur(a * b) - mu_a * mu_b
    num = (2 * mu_a * mu_b + c1) * (2 * cov + c2)
    den = (mu_a**2 + mu_b**2 + c1) * (var_a + var_b + c2)
    return (num / den).reshape(len(a), -1).mean(axis=1)


def pyramid_ssim(pred: np.ndarray, gt: np.ndarray, cfg: VisualRewardConfig) -> float:
    """Eq. app_pyramid_ssim: (1 / 4T) sum over scales and frames of SSIM."""
    total = 0.0
    a, b = pred, gt
    for m in range(cfg.scales):
        if m:
            a, b = avg_pool2(a), avg_pool2(b)
        total += float(ssim(a, b, cfg).mean())
    return total / cfg.scales


def charbonnier(a: np.ndarray, b: np.ndarray, eps: float) -> float:
    """Mean Charbonnier error sqrt(d^2 + eps^2), clipped to [0, 1]; 0 for empty inputs."""
    if a.size == 0:
        return 0.0
    return float(np.clip(np.sqrt((a - b) ** 2 + eps**2).mean(), 0.0, 1.0))


def motion_magnitude(frames: np.ndarray) -> float:
    """M: mean absolute RGB change between adjacent frames (0 for a single frame)."""
    if len(frames) < 2:
        return 0.0
    return float(np.abs(np.diff(frames, axis=0)).mean())


def intensity_jump(frames: np.ndarray) -> float:
    """Delta_int: the largest change of the frame-mean intensity between adjacent frames."""
    if len(frames) < 2:
        return 0.0
    return float(np.abs(np.diff(frames.mean(axis=(1, 2, 3)))).max())


def mean_frame_std(frames: np.ndarray) -> float:
    return float(frames.reshape(len(frames), -1).std(axis=1).mean())


@dataclass(frozen=True)
class Degradation:
    factor: float
    reasons: tuple[str, ...]  # every rule that fired; the factor is the smallest of their caps


def degradation(raw: np.ndarray, pred: np.ndarray | None, gt: np.ndarray | None, prefix: np.ndarray | None,
                cfg: VisualRewardConfig) -> Degradation:
    """D_deg of a generated video.

    `raw` is the prediction as generated (float, any range); `pred`, `gt` (T, h, w, 3) and
    `prefix` (h, w, 3) are the clipped, resized evaluation frames (None when `raw` is invalid).
    """
    if not np.isfinite(raw).all():
        return Degradation(0.0, ("non-finite",))
    outside = float(((raw < 0.0) | (raw > 1.0)).mean())
    if outside > cfg.invalid_out_of_range:
        return Degradation(0.0, ("out-of-range",))
    std = mean_frame_std(pred)
    if std < cfg.invalid_std:
        return Degradation(0.0, ("low-variance",))
    caps: list[tuple[float, str]] = []
    m_gt, m_pred = motion_magnitude(gt), motion_magnitude(pred)
    if m_gt >= cfg.frozen_gt_motion and m_pred < max(cfg.frozen_abs, cfg.frozen_rel * m_gt):
        caps.append((cfg.severe_cap, "frozen"))
    if prefix is not None:
        gt_change = float(np.abs(gt - prefix).mean())
        copy_error = float(np.abs(pred - prefix).mean())
        if gt_change >= cfg.copy_gt_change and copy_error <= cfg.copy_error:
            caps.append((cfg.severe_cap, "prefix-copy"))
    if std < cfg.low_std:
        caps.append((cfg.mild_cap, "low-contrast"))
    mean = float(pred.mean())
    if not cfg.intensity_range[0] <= mean <= cfg.intensity_range[1]:
        caps.append((cfg.mild_cap, "exposure"))
    lo, hi = cfg.saturation_levels
    if float(((pred <= lo) | (pred >= hi)).mean()) > cfg.saturation_fraction:
        caps.append((cfg.mild_cap, "saturation"))
    if intensity_jump(pred) > max(cfg.flicker_abs, cfg.flicker_rel * intensity_jump(gt)):
        caps.append((cfg.mild_cap, "flicker"))
    if m_pred > max(cfg.motion_abs, cfg.motion_rel * m_gt):
        caps.append((cfg.mild_cap, "excessive-motion"))
    if not caps:
        return Degradation(1.0, ())
    return Degradation(min(c for c, _ in caps), tuple(r for _, r in caps))


@dataclass(frozen=True)
class VisualScore:
    reward: float  # R_vision-base = D_deg * Q_v
    quality: float  # Q_v
    ssim: float  # S_Pyr-SSIM
    charb: float  # E_charb
    temp: float  # E_temp
    degradation: Degradation


def evaluation_frames(frames, cfg: VisualRewardConfig) -> np.ndarray:
    """Frames clipped to [0, 1] and resized to the evaluation resolution (non-finite values become 0)."""
    unit = np.nan_to_num(as_unit(frames), nan=0.0, posinf=1.0, neginf=0.0)
    return resize_frames(np.clip(unit, 0.0, 1.0), cfg.height, cfg.width)


def visual_quality(pred_future, gt_future, prefix, cfg: VisualRewardConfig) -> VisualScore:
    """R_vision-base of generated future frames (T, H, W, 3) against reference frames (T, H', W', 3).

    `pred_future` is the decoded video without its first (target-prefix) frame; uint8 or float in
    [0, 1]. `prefix` is the target-prefix frame (H', W', 3) or None (no prefix-copying check).
    """
    raw = as_unit(pred_future)
    gt = evaluation_frames(gt_future, cfg)
    if raw.ndim != 4 or raw.shape[-1] != 3 or len(raw) != len(gt):
        raise ValueError(f"predicted future frames must be ({len(gt)}, H, W, 3), got shape {raw.shape}")
    pred = evaluation_frames(raw, cfg)
    pre = None if prefix is None else evaluation_frames(np.asarray(prefix)[None], cfg)[0]
    s = pyramid_ssim(pred, gt, cfg)
    e_charb = charbonnier(pred, gt, cfg.charb_eps)
    e_temp = charbonnier(np.diff(pred, axis=0), np.diff(gt, axis=0), cfg.charb_eps)
    q = cfg.w_ssim * s + cfg.w_charb * (1.0 - e_charb) + cfg.w_temp * (1.0 - e_temp)
    deg = degradation(raw, pred, gt, pre, cfg)
    return VisualScore(reward=deg.factor * q, quality=q, ssim=s, charb=e_charb, temp=e_temp, degradation=deg)


def visual_reward(pred_future, record: RewardRecord, recipe: Recipe) -> VisualScore:
    """R_vision-base of one generated sample against its record's reference future frames."""
    gt = record.require("future_frames", "visual reward")
    prefix = record.require("current_frame", "visual reward (prefix-copying check)")
    return visual_quality(pred_future, gt, prefix, recipe.rewards.visual)
