"""Chunk-wise stopping reward R_c^stop (paper Appendix A.5, eqs. app_stop_*).

R_c^stop = clip(R_c,well + R_c,hard - w_exit I_c^exit, -1, 1), where

- R_c,well = sum over the chunk's transitions j >= j_enter of
  w_U (U(d_j) - U(d_{j+1})) - w_E E_j, with U(d) = (d / r_g)^2 / 2 on the occupancy-geodesic
  distance (Euclidean where the geodesic query is invalid) of the navigated positions and the
  per-action energy E_j = |dp_j| / r_g + w_psi (|dpsi_j| - delta_psi)_+ / tau_psi of the predicted
  action (what the policy asked for, even where contact clipped it);
- R_c,hard = r_succ or r_fail for a chunk the deployment detector classifies as STOP, by whether
  the position at the chunk's beginning lies within r_g (Euclidean) of the goal; 0 otherwise;
- I_c^exit = 1 when one of the chunk's transitions j >= j_enter leaves the goal region.

Without goal entry the well and exit terms are 0, so such a chunk earns only its hard STOP term.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..recipe import Recipe
from ..sim.scene import Scene
from .execution import PlanRollout, checked_rollout, goal_distances
from .record import RewardRecord


@dataclass(frozen=True)
class StoppingTerms:
    """Per-chunk (B,) arrays."""

    reward: np.ndarray
    well: np.ndarray
    hard: np.ndarray
    exit: np.ndarray  # I_c^exit (0/1)
    stop: np.ndarray  # bool: the detector classifies the chunk as STOP


def potential(d, radius: float) -> np.ndarray:
    """U(d) = (d / r_g)^2 / 2."""
    return 0.5 * (np.asarray(d, dtype=np.float64) / radius) ** 2


def action_energy(actions, recipe: Recipe) -> np.ndarray:
    """E_j per action (N,)."""
    cfg = recipe.rewards.stopping
    a = np.asarray(actions, dtype=np.float64).reshape(-1, 3)
    return np.linalg.norm(a[:, :2], axis=1) / cfg.goal_radius_m + cfg.w_yaw * np.maximum(
        np.abs(a[:, 2]) - cfg.yaw_deadband, 0.0) / cfg.yaw_scale


def stopping_reward(actions, record: RewardRecord, scene: Scene, recipe: Recipe,
                    rollout: PlanRollout | None = None) -> StoppingTerms:
    """R_c^stop for the B chunks of a generated plan (32, 3) at the record's state."""
    cfg = recipe.rewards.stopping
    acts, ro = checked_rollout(actions, record, scene, recipe, rollout)
    n, b = ro.per_block, ro.chunks
    q = ro.positions
    euclid = np.linalg.norm(q - record.goal, axis=1)
    inside = euclid <= cfg.goal_radius_m
    u = potential(goal_distances(scene, record.goal, q, recipe.sim.agent_dilation_px), cfg.goal_radius_m)
    energy = action_energy(acts, recipe)
    well, hard, exit_, stop = np.zeros(b), np.zeros(b), np.zeros(b), np.zeros(b, dtype=bool)
    for c in range(b):
        s, full = c * n, (c + 1) * n
        if ro.entry is not None:
            j = np.arange(max(s, ro.entry), full)
            well[c] = float((cfg.w_potential * (u[j] - u[j + 1]) - cfg.w_energy * energy[j]).sum())
            exit_[c] = float(np.any(inside[j] & ~inside[j + 1]))
        stop[c] = ro.stops[c][1] is not None
        if stop[c]:
            hard[c] = cfg.r_success if euclid[s] <= cfg.goal_radius_m else cfg.r_fail
    reward = np.clip(well + hard - cfg.w_exit * exit_, -1.0, 1.0)
    return StoppingTerms(reward=reward, well=well, hard=hard, exit=exit_, stop=stop)
