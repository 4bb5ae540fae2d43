"""Chunk-wise navigation reward R_c^nav (paper Appendix A.5, eqs. app_navigation_reward*).

R~_c = w_P P_c + w_L S_c^len + w_G G_c + w_entry I_c^entry - w_coll I_c^coll - w_D D_c - w_B B_c
       - w_path Y_c^path - w_rate Y_c^rate - w_gross Y_c^gross,  R_c = clip(R~_c, -1, 1).

Position terms read the navigated positions of :func:`~.execution.rollout_plan` (chunk 1 as
deployment would execute it). A chunk's navigation-scored portion runs from its first transition
to the earliest of its end, its STOP (the per-chunk deployment detector) and the goal-entry
transition; P, G, D, B and the yaw terms see only that portion, S^len always sees the chunk's 8
predicted actions. Chunks after the goal-entry chunk belong to the stopping stream, chunks after
the first hard-collision chunk are masked, and a plan that starts inside the goal region has no
navigation chunk at all (its transitions are all stopping-stream transitions): masked chunks
have `valid = False` and reward 0.

Headings: theta^a_i is the cumulative predicted yaw before step i; theta^p_i the heading of
navigated step i relative to the first step (the local +x axis when that step is numerically
stationary; stationary steps keep the last valid heading); theta^GT_i the same construction on the
expert's steps. B_c's tangents are those of the expert's segment (from its 33 positions) nearest
each step's midpoint. D_c measures against the complete ground-truth route of the record: the
expert's corrective path from this state (its 33 positions) together with the record's `route`
(the episode's expert route). A DAgger state can lie far off the episode's original route, and the
expert's correction from it must not count as deviation; on the route the two coincide.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..recipe import Recipe
from ..sim.geometry import rotation, wrap_angle
from ..sim.scene import Scene
from .execution import STATIONARY_EPS_M, PlanRollout, checked_rollout, goal_distances
from .record import RewardRecord

TERMS = ("progress", "length", "goal", "entry", "collision", "route", "backward", "yaw_path", "yaw_rate", "yaw_gross")


def polyline_distance(points, polyline) -> np.ndarray:
    """Distance (N,) from each point to the nearest segment of a polyline (M, 2); a single vertex works too."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    line = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    if len(line) == 1:
        return np.linalg.norm(p - line[0], axis=1)
    a, b = line[:-1], line[1:]
    ab = b - a
    denom = np.maximum((ab**2).sum(axis=1), 1e-18)
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(axis=2) / denom[None], 0.0, 1.0)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(p[:, None, :] - closest, axis=2).min(axis=1)


def nearest_tangents(points, polyline) -> np.ndarray | None:
    """Unit tangent (N, 2) of the polyline's non-degenerate segment nearest each point; None if it has none."""
    line = np.asarray(polyline, dtype=np.float64).reshape(-1, 2)
    seg = np.diff(line, axis=0)
    length = np.linalg.norm(seg, axis=1)
    keep = length > STATIONARY_EPS_M
    if not keep.any():
        return None
    a, ab, tangents = line[:-1][keep], seg[keep], seg[keep] / length[keep, None]
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    t = np.clip(((p[:, None, :] - a[None]) * ab[None]).sum(axis=2) / (length[keep] ** 2)[None], 0.0, 1.0)
    dist = np.linalg.norm(p[:, None, :] - (a[None] + t[..., None] * ab[None]), axis=2)
    return tangents[dist.argmin(axis=1)]


def step_headings(local_steps) -> np.ndarray:
    """Heading (N,) of each local XY step relative to the first step, with the +x / last-valid fallbacks."""
    steps = np.asarray(local_steps, dtype=np.float64).reshape(-1, 2)
    length = np.linalg.norm(steps, axis=1)
    absolute = np.arctan2(steps[:, 1], steps[:, 0])
    reference = absolute[0] if length[0] > STATIONARY_EPS_M else 0.0
    out = np.empty(len(steps))
    last = 0.0
    for i in range(len(steps)):
        if length[i] > STATIONARY_EPS_M:
            last = float(wrap_angle(absolute[i] - reference))
        out[i] = last
    return out


def deadzone(error, width: float) -> np.ndarray:
    """dz_w(e) = sign(e) (|e| - w)_+."""
    e = np.asarray(error, dtype=np.float64)
    return np.sign(e) * np.maximum(np.abs(e) - width, 0.0)


@dataclass(frozen=True)
class NavigationTerms:
    """Per-chunk (B,) arrays: the clipped reward, its validity mask and every term before weighting."""

    reward: np.ndarray
    valid: np.ndarray
    unclipped: np.ndarray
    terms: dict[str, np.ndarray]
    scored: np.ndarray  # (B, 2) int: [start, end) transitions of each chunk's navigation-scored portion


def navigation_reward(actions, record: RewardRecord, scene: Scene, recipe: Recipe,
                      rollout: PlanRollout | None = None) -> NavigationTerms:
    """R_c^nav for the B chunks of a generated plan (32, 3) at the record's state."""
    cfg = recipe.rewards.navigation
    acts, ro = checked_rollout(actions, record, scene, recipe, rollout)
    n, b = ro.per_block, ro.chunks
    q = ro.positions
    yaw0 = record.pose[2]
    to_local = rotation(yaw0)  # local = world_step @ R (R maps local to world)
    steps_world = np.diff(q, axis=0)
    steps_local = steps_world @ to_local
    step_len = np.linalg.norm(steps_world, axis=1)
    dist = goal_distances(scene, record.goal, q, recipe.sim.agent_dilation_px)

    theta_a = np.concatenate([[0.0], np.cumsum(acts[:-1, 2])])
    theta_p = step_headings(steps_local)
    theta_p_next = np.append(theta_p[1:], theta_p[-1])
    expert_local = np.diff(record.expert_positions, axis=0) @ to_local
    theta_gt = step_headings(expert_local)
    mids = q[:-1] + 0.5 * steps_world
    tangents = nearest_tangents(mids, record.expert_positions)
    route_d = np.minimum(polyline_distance(q, record.route), polyline_distance(q, record.expert_positions))
    dz = np.radians(cfg.yaw_deadzone_deg)

    gt_len = np.linalg.norm(record.expert_actions[:, :2], axis=1)
    pred_len = np.linalg.norm(acts[:, :2], axis=1)
    cc, ce = ro.collision_chunk, ro.entry_chunk
    terms = {k: np.zeros(b) for k in TERMS}
    valid = np.zeros(b, dtype=bool)
    scored = np.zeros((b, 2), dtype=np.int64)
    for c in range(b):
        s, full = c * n, (c + 1) * n
        k, reason = ro.stops[c]
        e = s + k if reason is not None else full
        if ce is not None and ce == c:
            e = min(e, ro.entry)
        scored[c] = (s, e)
        after_entry = ro.entry == 0 or (ce is not None and c > ce)
        valid[c] = not after_entry and not (cc is not None and c > cc)
        l_nav = float(gt_len[s:e].sum())
        terms["progress"][c] = np.clip((dist[s] - dist[e]) / max(l_nav, cfg.delta_l), -1.0, 1.0)
        l_pred, l_gt = float(pred_len[s:full].sum()), float(gt_len[s:full].sum())
        terms["length"][c] = np.exp(-((abs(l_pred - l_gt) / (cfg.gamma_l * l_gt + cfg.beta_l)) ** 2))
        terms["goal"][c] = np.exp(-dist[e] / cfg.tau_g) - np.exp(-dist[s] / cfg.tau_g)
        terms["entry"][c] = float(ce is not None and ce == c)
        terms["collision"][c] = float(cc is not None and cc == c)
        if e > s:
            over = np.maximum(route_d[s + 1:e + 1] - cfg.route_free_m, 0.0)
            terms["route"][c] = np.clip(np.sqrt(np.mean(over**2)) / cfg.route_scale_m, 0.0, 1.0)
        idx = np.arange(s, e)
        moving = idx[step_len[s:e] > cfg.min_step_m]
        if moving.size:
            if tangents is not None:
                cos = (steps_world[moving] * tangents[moving]).sum(axis=1) / step_len[moving]
                terms["backward"][c] = np.maximum(-cos, 0.0).mean()
            terms["yaw_path"][c] = (0.5 * (1 - np.cos(deadzone(wrap_angle(theta_a[moving] - theta_p[moving]), dz)))).mean()
            rate = wrap_angle(acts[moving, 2] - wrap_angle(theta_p_next[moving] - theta_p[moving]))
            terms["yaw_rate"][c] = (0.5 * (1 - np.cos(deadzone(rate, dz)))).mean()
            gross = -np.cos(np.abs(wrap_angle(theta_a[moving] - theta_gt[moving])))
            terms["yaw_gross"][c] = np.clip(gross, 0.0, 1.0).mean()
    unclipped = (
        cfg.w_progress * terms["progress"] + cfg.w_length * terms["length"] + cfg.w_goal * terms["goal"]
        + cfg.w_entry * terms["entry"] - cfg.w_collision * terms["collision"] - cfg.w_route * terms["route"]
        - cfg.w_backward * terms["backward"] - cfg.w_yaw_path * terms["yaw_path"] - cfg.w_yaw_rate * terms["yaw_rate"]
        - cfg.w_yaw_gross * terms["yaw_gross"]
    )
    reward = np.where(valid, np.clip(unclipped, -1.0, 1.0), 0.0)
    return NavigationTerms(reward=reward, valid=valid, unclipped=unclipped, terms=terms, scored=scored)
