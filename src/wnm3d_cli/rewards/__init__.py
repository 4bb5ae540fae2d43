"""Stage-III reward streams (paper Appendix A.5): visual, navigation and stopping.

Every reward is a pure function of the generated sample (future frames, 32 local actions), the
record's reference annotations (:class:`RewardRecord`) and the scene; the simulator is never
stepped. :func:`score_sample` computes all three streams of one sample, sharing the plan rollout.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..recipe import Recipe
from ..sim.scene import Scene
from .execution import PlanRollout, chunk_stops, goal_entry, rollout_plan
from .flow import FlowRidge, FlowScore, flow_reward, load_flow_ridge
from .navigation import NavigationTerms, navigation_reward
from .record import RewardRecord
from .stopping import StoppingTerms, stopping_reward
from .visual import VisualScore, visual_reward


@dataclass(frozen=True)
class SampleRewards:
    """The three streams of one generated world-action sample."""

    visual: float  # R^v = R_vision-base + R_flow
    navigation: np.ndarray  # (B,) R_c^nav, 0 where masked
    navigation_valid: np.ndarray  # (B,) bool
    stopping: np.ndarray  # (B,) R_c^stop
    details: dict  # the per-stream score objects, for logging


def score_sample(frames, actions, record: RewardRecord, scene: Scene, recipe: Recipe,
                 ridge: FlowRidge | None) -> SampleRewards:
    """All reward streams of one sample: `frames` are its generated future frames (without the prefix).

    With `ridge=None` the flow-action bonus is left out (R^v = R_vision-base).
    """
    vis = visual_reward(frames, record, recipe)
    flow = None if ridge is None else flow_reward(frames, actions, record, ridge, vis.degradation.factor, recipe)
    ro = rollout_plan(scene, record.pose, actions, record.goal, recipe)
    nav = navigation_reward(actions, record, scene, recipe, rollout=ro)
    stop = stopping_reward(actions, record, scene, recipe, rollout=ro)
    return SampleRewards(
        visual=vis.reward + (flow.reward if flow is not None else 0.0),
        navigation=nav.reward, navigation_valid=nav.valid, stopping=stop.reward,
        details={"visual": vis, "flow": flow, "navigation": nav, "stopping": stop, "rollout": ro},
    )


__all__ = [
    "FlowRidge",
    "FlowScore",
    "NavigationTerms",
    "PlanRollout",
    "RewardRecord",
    "SampleRewards",
    "StoppingTerms",
    "VisualScore",
    "chunk_stops",
    "flow_reward",
    "goal_entry",
    "load_flow_ridge",
    "navigation_reward",
    "rollout_plan",
    "score_sample",
    "stopping_reward",
    "visual_reward",
]
