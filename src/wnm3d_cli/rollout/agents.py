"""Built-in agents: the privileged expert (an upper bound) and two blind baselines (lower bounds).

None of them reads frames, so evaluating them never renders. `build_agent` is the one place that
turns an ``--agent`` name into an agent, the learned policy (``--policy CKPT``) included.
"""

from __future__ import annotations

import numpy as np

from ..errors import UserError
from ..recipe import ExpertConfig, Recipe
from ..sim.episodes import Episode
from ..sim.scene import Scene
from .harness import HORIZON, Observation

AGENTS = ("oracle", "forward", "random")
POLICY_AGENT = "policy"  # the learned policy: `--policy CKPT` rather than an --agent name


class OracleAgent:
    """Replans the A* expert from the true pose at every step; its targets past the goal are zero
    motion, so the harness's STOP rule ends the episode at the goal."""

    name = "oracle"

    def __init__(self, cfg: ExpertConfig, dilation_px: int):
        self.cfg = cfg
        self.dilation_px = dilation_px

    def reset(self, episode: Episode, scene: Scene, rng: np.random.Generator) -> None:
        self.goal = np.asarray(episode.goal, dtype=np.float64)

    def act(self, observation: Observation) -> np.ndarray:
        from ..expert import Unreachable, expert_actions_from

        state = observation.privileged
        try:
            return np.asarray(expert_actions_from(state.scene, state.pose, self.goal, self.cfg, horizon=HORIZON))
        except Unreachable:
            return np.zeros((HORIZON, 3))  # no route from here: stop where we are


class ForwardAgent:
    """Walks straight ahead at the expert's action spacing and never stops on its own."""

    name = "forward"

    def __init__(self, spacing_m: float):
        actions = np.zeros((HORIZON, 3))
        actions[:, 0] = spacing_m
        actions.setflags(write=False)
        self._actions = actions

    def reset(self, episode: Episode, scene: Scene, rng: np.random.Generator) -> None:
        pass

    def act(self, observation: Observation) -> np.ndarray:
        return self._actions.copy()


class RandomAgent:
    """A seeded random walker: each step heads off in a random direction within +-90 degrees of
    its heading, turning to face it over the executed block; it stops with probability
    `stop_probability` per replanning step (so episodes do end, and sometimes near the goal)."""

    name = "random"

    def __init__(self, spacing_m: float, execute_actions: int, stop_probability: float = 0.05):
        self.spacing = spacing_m
        self.execute = execute_actions
        self.stop_probability = stop_probability

    def reset(self, episode: Episode, scene: Scene, rng: np.random.Generator) -> None:
        self.rng = rng

    def act(self, observation: Observation) -> np.ndarray:
        if self.rng.random() < self.stop_probability:
            return np.zeros((HORIZON, 3))
        direction = self.rng.uniform(-np.pi / 2, np.pi / 2)
        speed = self.spacing * self.rng.uniform(0.5, 1.0)
        actions = np.zeros((HORIZON, 3))
        actions[:, 0] = speed * np.cos(direction)
        actions[:, 1] = speed * np.sin(direction)
        actions[: self.execute, 2] = direction / self.execute
        return actions


def build_agent(name: str, recipe: Recipe, *, policy=None, seed: int | None = None, device=None,
                record: tuple[str, ...] = ()):
    """The agent an ``--agent`` name stands for, configured from the recipe.

    ``"policy"`` is the world-action model of ``policy`` (a checked
    :class:`~wnm3d_cli.rollout.policy.PolicySpec`), sampling with inference ``seed`` (default: the
    recipe's ``eval.seed``) on ``device``, keeping the plans of the ``record`` episode ids (videos).
    """
    if name == POLICY_AGENT:
        if policy is None:
            raise UserError("the policy agent needs a checkpoint (--policy CKPT)")
        from .policy import load_policy_agent

        return load_policy_agent(policy, recipe.eval.seed if seed is None else seed, device, record)
    if name == "oracle":
        return OracleAgent(recipe.expert, recipe.sim.agent_dilation_px)
    if name == "forward":
        return ForwardAgent(recipe.expert.action_spacing_m)
    if name == "random":
        return RandomAgent(recipe.expert.action_spacing_m, recipe.eval.execute_actions)
    raise UserError(f"unknown agent {name!r}; expected one of {', '.join(AGENTS)}")
