"""Action targets of paper eq. physical_action from an expert plan.

Action j is the move from sample j to sample j + 1 of the plan, written in the one fixed local
frame of the anchor sample (the replanning pose): the XY difference rotated into that frame and
the wrapped difference of the tangent headings. Integrating the actions with
`sim.geometry.integrate_actions` from the anchor therefore reproduces the plan's samples. Past the
goal the plan is held at its last sample, so the remaining actions are exactly zero motion (the
harness's STOP signal).
"""

from __future__ import annotations

import numpy as np

from ..errors import UserError
from ..recipe import ExpertConfig
from ..sim.geometry import local_increments
from ..sim.scene import Scene
from .plan import ExpertPlan, plan_expert


def expert_actions(plan: ExpertPlan, index: int = 0, horizon: int = 32) -> np.ndarray:
    """(horizon, 3) local (dx, dy, dyaw) targets anchored at sample `index` of `plan`."""
    if not 0 <= index < len(plan.points):
        raise UserError(f"expert_actions: index {index} outside the plan's {len(plan.points)} samples")
    if horizon < 0:
        raise UserError(f"expert_actions: horizon must be non-negative, got {horizon}")
    return local_increments(plan.poses, int(index), int(horizon))


def expert_actions_from(scene: Scene, pose, goal_xy, cfg: ExpertConfig, horizon: int = 32) -> np.ndarray:
    """Corrective targets from an arbitrary (policy-visited) pose: replan, then anchor at the pose."""
    pose = np.asarray(pose, dtype=np.float64).reshape(3)
    plan = plan_expert(scene, pose[:2], goal_xy, cfg, start_yaw=float(pose[2]))
    return expert_actions(plan, 0, horizon)
