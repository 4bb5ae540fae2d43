"""The Stage-III objective as pure functions (paper Sec. 3.4, eqs. counterfactual_grpo_adv,
stage3_action_loss, stage3_total_loss, app_ppo_clip, app_navigation_loss_aggregation and
app_stopping_loss_aggregation).

Layout: a stratum's samples are rows ``h * N + n`` (branch h of condition n); a group is one
condition's H branches, so group arrays are ``[N, H]`` and per-chunk ones ``[N, H, B]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from ..recipe import GrpoConfig


def group_advantages(rewards, valid=None, eps: float = 1e-4) -> np.ndarray:
    """``(R - mu) / (sigma + eps)`` within each group, along the branch axis (axis 1).

    ``rewards`` is ``[N, H]`` or ``[N, H, B]``; ``valid`` (same shape, bool) masks members out of
    their group's statistics. Members that are masked, groups whose valid rewards tie exactly, and
    groups with fewer than two valid members get advantage 0. sigma is the population standard
    deviation of the valid members (the normaliser of mu, 1/H, applied to the spread as well).
    """
    r = np.asarray(rewards, dtype=np.float64)
    ok = np.ones(r.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != r.shape:
        raise ValueError("valid must have the rewards' shape")
    count = ok.sum(axis=1, keepdims=True)
    safe = np.where(ok, r, 0.0)
    mu = safe.sum(axis=1, keepdims=True) / np.maximum(count, 1)
    sigma = np.sqrt((np.where(ok, r - mu, 0.0) ** 2).sum(axis=1, keepdims=True) / np.maximum(count, 1))
    hi = np.where(ok, r, -np.inf).max(axis=1, keepdims=True)
    lo = np.where(ok, r, np.inf).min(axis=1, keepdims=True)
    live = ok & (count >= 2) & (hi > lo)
    return np.where(live, r - mu, 0.0) / np.where(live, sigma + eps, 1.0)


def group_spread(rewards, valid=None) -> tuple[float, float]:
    """(mean within-group standard deviation, fraction of groups with zero spread or < 2 valid members)."""
    r = np.asarray(rewards, dtype=np.float64)
    ok = np.ones(r.shape, dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    r = np.moveaxis(r, 1, -1).reshape(-1, r.shape[1])
    ok = np.moveaxis(ok, 1, -1).reshape(-1, ok.shape[1])
    stds, zero = [], 0
    for row, mask in zip(r, ok):
        vals = row[mask]
        if len(vals) < 2 or vals.max() == vals.min():
            zero += 1
        stds.append(float(vals.std()) if len(vals) else 0.0)
    return float(np.mean(stds)), zero / max(1, len(r))


def clipped_surrogate(ratio: Tensor, advantage: Tensor, eps: float) -> Tensor:
    """Elementwise eq. app_ppo_clip: ``-min(r A, clip(r, 1 - eps, 1 + eps) A)``."""
    return -torch.minimum(ratio * advantage, ratio.clamp(1.0 - eps, 1.0 + eps) * advantage)


@dataclass(frozen=True)
class StratumRatios:
    """Current-to-old density ratios of one replayed transition: ``visual [R]``, ``action [R, B]``."""

    visual: Tensor
    action: Tensor


def stage3_loss(ratios: StratumRatios, adv_visual: Tensor, adv_nav: Tensor, adv_stop: Tensor,
                cfg: GrpoConfig) -> tuple[Tensor, dict[str, float]]:
    """``L_v + lambda_act (L_nav + lambda_stop L_stop)`` for one stratum's rows.

    L_v routes the visual advantage through r^v; chunk c's navigation and stopping advantages go
    through r^a_c; L_nav weights the chunks by alpha_c, L_stop averages them (1/B). Expectations
    are means over the rows.
    """
    alpha = torch.as_tensor(cfg.chunk_weights, dtype=ratios.action.dtype)
    l_v = clipped_surrogate(ratios.visual, adv_visual, cfg.clip_visual).mean()
    l_nav_c = clipped_surrogate(ratios.action, adv_nav, cfg.clip_action).mean(dim=0)
    l_stop_c = clipped_surrogate(ratios.action, adv_stop, cfg.clip_action).mean(dim=0)
    l_nav = (alpha * l_nav_c).sum()
    l_stop = l_stop_c.mean()
    loss = l_v + cfg.lambda_act * (l_nav + cfg.lambda_stop * l_stop)
    return loss, {"loss_visual": float(l_v.detach()), "loss_nav": float(l_nav.detach()),
                  "loss_stop": float(l_stop.detach())}


def ratio_stats(ratios: StratumRatios, cfg: GrpoConfig) -> dict[str, float]:
    """Mean ratios and the fractions of rows (visual) / row-chunks (action) outside the clip range."""
    rv, ra = ratios.visual.detach().double(), ratios.action.detach().double()
    return {
        "ratio_visual_mean": float(rv.mean()),
        "ratio_visual_max_dev": float((rv - 1).abs().max()),
        "ratio_action_mean": float(ra.mean()),
        "ratio_action_max_dev": float((ra - 1).abs().max()),
        "clip_frac_visual": float(((rv - 1).abs() > cfg.clip_visual).double().mean()),
        "clip_frac_action": float(((ra - 1).abs() > cfg.clip_action).double().mean()),
    }
