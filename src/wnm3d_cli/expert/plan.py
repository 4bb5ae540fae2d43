"""The A* expert: a collision-free, evenly spaced trajectory with tangent headings.

Planning uses a wider margin (`plan_dilation_px`) than execution (the scene's 4-px agent
dilation) so that smoothing and the chords between samples have room to cut corners without
touching what the motion check blocks. When the wider margin swallows the start or the goal
(next to a wall, in a doorway), the free cells of the execution map around that endpoint are
opened up first; only if no route exists even then does the whole plan use the execution map.

If the agent faces away from the route, the plan opens with in-place rotations of at most
`max_turn_deg` each; the last share of the turn rides on the first translating step. The
rotations are few (at most three for a full about-turn), so the first 8-action block still
translates well beyond the harness's 0.15 m STOP threshold.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import UserError
from ..recipe import ExpertConfig
from ..sim.geometry import wrap_angle, world_cell
from ..sim.motion import segments_free
from ..sim.scene import AGENT_DILATION_PX, Scene
from .astar import astar
from .geodesic import geodesic_field
from .smoothing import densify, resample_chords, shortcut, smooth, tangent_headings

SMOOTH_STEP_FRACTION = 0.5  # smoothing runs on a polyline densified to half the action spacing


class Unreachable(UserError):
    """A task the expert cannot plan; `reason` is 'start blocked', 'goal blocked' or 'no path'."""

    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason = reason

    def __reduce__(self):  # survives the trip back from a worker process
        return (type(self), (self.reason, str(self)))


@dataclass(frozen=True, eq=False)
class ExpertPlan:
    """One expert trajectory in world coordinates (metres, radians)."""

    scene_id: str
    start: np.ndarray  # (2,)
    goal: np.ndarray  # (2,)
    points: np.ndarray  # (N, 2) samples: start (repeated for in-place turns) ... goal
    headings: np.ndarray  # (N,) yaw at each sample: start_yaw, turn steps, then tangents
    route: np.ndarray  # (M, 2) the shortcut polyline (corners = turns), before smoothing
    smoothed: np.ndarray  # (K, 2) the smoothed polyline the samples were taken from
    length_m: float  # translation along `points`
    geodesic_m: float  # geodesic start-goal distance on the execution map (the metrics' l)
    spacing_m: float
    dilation_px: int  # dilation of the map A* searched (plan margin, or the execution fallback)
    turn_samples: int  # leading samples that only rotate

    @property
    def poses(self) -> np.ndarray:
        return np.column_stack([self.points, self.headings])

    @property
    def num_actions(self) -> int:
        return len(self.points) - 1


def _cell(xy: np.ndarray, res: float) -> tuple[int, int]:
    return world_cell(float(xy[0]), float(xy[1]), res)


def _inside(grid: np.ndarray, rc: tuple[int, int]) -> bool:
    return 0 <= rc[0] < grid.shape[0] and 0 <= rc[1] < grid.shape[1]


def _open_around(plan: np.ndarray, execution: np.ndarray, cells, radius: int) -> np.ndarray:
    """`plan` with the execution map's free cells re-opened within `radius` of each cell."""
    out = plan.copy()
    yy, xx = np.mgrid[-radius : radius + 1, -radius : radius + 1]
    disk = xx * xx + yy * yy <= radius * radius
    for r, c in cells:
        r0, r1 = max(r - radius, 0), min(r + radius + 1, plan.shape[0])
        c0, c1 = max(c - radius, 0), min(c + radius + 1, plan.shape[1])
        sub = disk[r0 - (r - radius) : r1 - (r - radius), c0 - (c - radius) : c1 - (c - radius)]
        out[r0:r1, c0:c1] &= ~sub | execution[r0:r1, c0:c1]
    return out


def _search(scene: Scene, start: np.ndarray, goal: np.ndarray, cfg: ExpertConfig):
    """(grid, dilation, cell path) of the first map in the margin-then-fallback order with a route."""
    res = scene.resolution
    execution = scene.dilated_occupancy(AGENT_DILATION_PX)
    s, g = _cell(start, res), _cell(goal, res)
    where = f"in scene {scene.scene_id}"
    if not _inside(execution, s) or execution[s]:
        raise Unreachable("start blocked", f"start ({start[0]:.2f}, {start[1]:.2f}) is not on free floor {where}")
    if not _inside(execution, g) or execution[g]:
        raise Unreachable("goal blocked", f"goal ({goal[0]:.2f}, {goal[1]:.2f}) is not on free floor {where}")
    candidates = []
    if cfg.plan_dilation_px > AGENT_DILATION_PX:
        plan = scene.dilated_occupancy(cfg.plan_dilation_px)
        blocked = [rc for rc in (s, g) if plan[rc]]
        if blocked:
            radius = 2 * (cfg.plan_dilation_px - AGENT_DILATION_PX) + 2
            plan = _open_around(plan, execution, blocked, radius)
        candidates.append((plan, cfg.plan_dilation_px))
    candidates.append((execution, AGENT_DILATION_PX))
    for grid, dilation in candidates:
        path, _cost = astar(grid, s[0], s[1], g[0], g[1])
        if len(path):
            return grid, dilation, path
    raise Unreachable(
        "no path", f"no collision-free path from ({start[0]:.2f}, {start[1]:.2f}) to ({goal[0]:.2f}, {goal[1]:.2f}) {where}"
    )


def _trajectory(scene: Scene, grid: np.ndarray, path: np.ndarray, start: np.ndarray, goal: np.ndarray, cfg: ExpertConfig):
    """(route, smoothed, samples) in pixel units from an A* cell path."""
    res = scene.resolution
    execution = scene.dilated_occupancy(AGENT_DILATION_PX)
    if len(path) == 1:  # start and goal share a cell
        centres = np.vstack([start, goal]) / res
    else:
        centres = path[:, ::-1].astype(np.float64) + 0.5  # (row, col) -> (u, v)
        centres[0] = start / res
        centres[-1] = goal / res
    route = shortcut(grid, centres)
    spacing = cfg.action_spacing_m / res
    dense = densify(route, spacing * SMOOTH_STEP_FRACTION)
    for passes in range(cfg.smoothing_passes, -1, -1):
        smoothed = smooth(execution, dense, cfg.smoothing_window, passes)
        samples = resample_chords(smoothed, spacing, execution, False)
        if segments_free(execution, samples):
            return route, smoothed, samples
    # even the raw route's chords clip a corner (an endpoint opened up next to a wall): the
    # offending steps follow the polyline to its next vertex instead of cutting across
    smoothed = smooth(execution, dense, cfg.smoothing_window, cfg.smoothing_passes)
    return route, smoothed, resample_chords(smoothed, spacing, execution, True)


def plan_expert(scene: Scene, start_xy, goal_xy, cfg: ExpertConfig, start_yaw: float | None = None) -> ExpertPlan:
    """Plan from `start_xy` to `goal_xy`; raises :class:`Unreachable` with the reason when impossible."""
    start = np.asarray(start_xy, dtype=np.float64).reshape(2)
    goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(goal))):
        raise UserError("plan_expert: start and goal must be finite coordinates")
    res = scene.resolution
    grid, dilation, path = _search(scene, start, goal, cfg)
    route_px, smoothed_px, samples_px = _trajectory(scene, grid, path, start, goal, cfg)
    samples = samples_px * res
    samples[0], samples[-1] = start, goal
    headings = tangent_headings(samples)
    points, headings, turns = _with_initial_turn(samples, headings, start_yaw, math.radians(cfg.max_turn_deg))
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    return ExpertPlan(
        scene_id=scene.scene_id,
        start=start,
        goal=goal,
        points=points,
        headings=headings,
        route=route_px * res,
        smoothed=smoothed_px * res,
        length_m=float(steps.sum()),
        geodesic_m=geodesic_field(scene, goal, AGENT_DILATION_PX).distance(start),
        spacing_m=cfg.action_spacing_m,
        dilation_px=dilation,
        turn_samples=turns,
    )


def _with_initial_turn(samples: np.ndarray, tangents: np.ndarray, start_yaw: float | None, max_turn: float):
    """Replace the first heading by `start_yaw`, adding in-place rotation samples for large turns."""
    if start_yaw is None:
        return samples, tangents, 0
    start_yaw = float(wrap_angle(start_yaw))
    if len(samples) < 2:
        return samples, np.array([start_yaw]), 0
    if not max_turn > 0:
        raise UserError("expert.max_turn_deg must be positive")
    turn = float(wrap_angle(tangents[0] - start_yaw))
    pure = max(0, math.ceil(abs(turn) / max_turn - 1e-9) - 1)
    step = turn / (pure + 1)
    lead_yaw = wrap_angle(start_yaw + step * np.arange(pure + 1))
    points = np.vstack([np.repeat(samples[:1], pure + 1, axis=0), samples[1:]])
    headings = np.concatenate([lead_yaw, tangents[1:]])
    return points, headings, pure
