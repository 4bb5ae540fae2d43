"""Built-in agents: the privileged expert (an upper bound), two blind baselines (lower bounds)
and the behaviour-cloning baseline (the calibration of the world model).

The built-in three never read frames, so evaluating them never renders; the bc agent reads its
history views as the learned policy does. `build_agent` is the one place that turns an
``--agent`` name into an agent, the learned policy and the bc agent (``--policy CKPT``) included.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from ..checkpoint import open_checkpoint
from ..data.loader import history_indices
from ..data.normalize import ActionNormalizer
from ..errors import UserError
from ..expert import Unreachable, expert_actions_from
from ..models.bc import MODEL_NAME, area_downsample, build_bc_model, most_likely_block, tokenizer_for
from ..recipe import ExpertConfig, Recipe, first_difference
from ..sim.scene import Scene
from ..tasks.episodes import Episode
from .harness import AGENTS, BC_AGENT, HORIZON, POLICY_AGENT, Observation
from .policy import load_policy_agent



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
    ``"bc"`` is the behaviour-cloning network of ``policy`` (a checked :class:`BcSpec`) on ``device``.
    """
    if name == POLICY_AGENT:
        if policy is None:
            raise UserError("the policy agent needs a checkpoint (--policy CKPT)")
        return load_policy_agent(policy, recipe.eval.seed if seed is None else seed, device, record)
    if name == BC_AGENT:
        if not isinstance(policy, BcSpec):
            raise UserError("the bc agent needs a bc checkpoint (--policy CKPT from `wnm3d bc-train`)")
        return BcAgent.load(policy, device)
    if name == "oracle":
        return OracleAgent(recipe.expert, recipe.sim.agent_dilation_px)
    if name == "forward":
        return ForwardAgent(recipe.expert.action_spacing_m)
    if name == "random":
        return RandomAgent(recipe.expert.action_spacing_m, recipe.eval.execute_actions)
    raise UserError(f"unknown agent {name!r}; expected one of {', '.join(AGENTS)}")


# ---- the behaviour-cloning baseline -----------------------------------------------------------


def checkpoint_kind(config: dict[str, Any]) -> str:
    """What a checkpoint's config.json says it holds: ``bc``, a pretrained encoder's module name,
    or ``world-action`` (Stage I-III checkpoints name no model: they came first)."""
    if config.get("model") == MODEL_NAME:
        return MODEL_NAME
    if config.get("module"):
        return f"pretrained {config['module']}"
    return "world-action"


def is_bc_checkpoint(path: str | Path) -> bool:
    """Whether ``--policy path`` names a bc checkpoint (reads config.json only)."""
    return checkpoint_kind(open_checkpoint(path).config) == BC_AGENT


def bc_view(recipe: Recipe) -> dict[str, Any]:
    """What a bc checkpoint's weights and inputs depend on: another value here means another network."""
    from dataclasses import asdict

    bc, m = asdict(recipe.bc), recipe.model
    arch = {k: bc[k] for k in ("views", "height", "width", "channels", "strides", "feature_width", "embed_width",
                               "film", "hidden", "modes")}
    return {"bc": arch, "frames": [recipe.sim.height, recipe.sim.width],
            "actions": [m.actions_per_block, m.action_dims, m.action_scale, m.action_width],
            "tokenizer": [m.context.vocab_size, m.dit.text_len]}


@dataclass(frozen=True)
class BcSpec:
    """A bc checkpoint validated against the evaluation's recipe, before any weight is loaded."""

    path: Path
    recipe: Recipe  # the recipe the agent runs under (the caller's, if compatible, else the checkpoint's)
    checkpoint_recipe: Recipe
    config: dict[str, Any]
    config_sha256: str

    @property
    def identity(self) -> dict[str, Any]:
        """What names the checkpoint in a results folder's key (run.json)."""
        return {
            "path": str(self.path),
            "model": BC_AGENT,
            "recipe_hash": self.config.get("recipe_hash"),
            "step": self.config.get("step"),
            "config_sha256": self.config_sha256,
        }


def inspect_bc(path: str | Path, recipe: Recipe | None = None) -> BcSpec:
    """Open and check a bc checkpoint; a missing, foreign (world-action, encoder) or mismatched one is a UserError.

    ``recipe``, when given, must agree with the checkpoint's on everything the network depends on
    (:func:`bc_view`) and then supplies the evaluation settings and ``bc.stop_threshold``.
    """
    what = f"--policy {path}"
    ckpt = open_checkpoint(path)
    kind = checkpoint_kind(ckpt.config)
    if kind != BC_AGENT:
        raise UserError(f"{what} is a {kind} checkpoint, not a bc checkpoint (from `wnm3d bc-train`)")
    ckpt_recipe = ckpt.recipe(what)
    if recipe is not None and bc_view(recipe) != bc_view(ckpt_recipe):
        raise UserError(f"{what} was trained under another recipe ({first_difference(bc_view(ckpt_recipe), bc_view(recipe))})")
    recipe = recipe if recipe is not None else ckpt_recipe
    m = recipe.model
    # the agent returns its N_a actions padded with zero rows; an executed zero row would be a STOP
    if recipe.eval.execute_actions > m.actions_per_block:
        raise UserError(f"{what}: eval.execute_actions ({recipe.eval.execute_actions}) exceeds the "
                        f"{m.actions_per_block} actions the bc head predicts")
    normalizer = ActionNormalizer.from_dict(ckpt.action_stats())
    if normalizer.dims != m.action_dims:
        raise UserError(f"{what}: action_stats.json has {normalizer.dims} dims, the model {m.action_dims}")
    return BcSpec(ckpt.path.resolve(), recipe, ckpt_recipe, dict(ckpt.config), ckpt.config_digest())


class BcAgent:
    """The bc network as an agent: one instance serves a whole batch of episodes (it keeps no
    per-episode state), so :meth:`act_batch` predicts a round in one forward pass.

    It sees what training showed it: ``bc.views`` frames of its own trajectory at
    ``history_indices(t, views)``, area-downsampled as the training frames were, and the
    instruction through the same tokenizer. When the stop head's probability exceeds
    ``bc.stop_threshold`` it returns zero motion, so the harness's STOP rule (a block shorter than
    ``eval.stop_translation_m``) ends the episode; otherwise the decoded first block, padded with
    zero rows to HORIZON (never executed: ``execute_actions <= N_a``, see :func:`inspect_bc`).
    """

    name = BC_AGENT

    def __init__(self, model, normalizer, recipe: Recipe, device, spec: BcSpec | None = None):
        import torch

        self.model = model.eval()
        self.normalizer = normalizer
        self.recipe = recipe
        self.device = torch.device(device)
        self.spec = spec
        self.tokenizer = tokenizer_for(recipe)

    @classmethod
    def load(cls, spec: BcSpec, device=None) -> "BcAgent":
        import torch

        device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        ckpt = open_checkpoint(spec.path)
        model = build_bc_model(spec.checkpoint_recipe, seed=0)
        try:
            model.load_state_dict(ckpt.state_dict(), strict=True)
        except RuntimeError as exc:
            raise UserError(f"--policy {spec.path} does not fit its own recipe ({str(exc).splitlines()[0]})") from None
        return cls(model.to(device), ActionNormalizer.from_dict(ckpt.action_stats()), spec.recipe, device, spec)

    def reset(self, episode: Episode, scene: Scene, rng: np.random.Generator) -> None:
        pass

    def views(self, observation: Observation) -> np.ndarray:
        """uint8 (views, h, w, 3): the history frames at this step, at the bc view size."""
        bc = self.recipe.bc
        frames = observation.frames.get(history_indices(len(observation.frames) - 1, bc.views))
        return area_downsample(frames, bc.height, bc.width)

    def predict(self, views: np.ndarray, instructions: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
        """(normalised first blocks (n, N_a, dims), stop probabilities (n,)) of views (n, K, h, w, 3).

        Each row runs in a batch of its own beside a copy of itself: CPU kernels pick their blocking
        by the batch size, and this network's rows round differently (~1e-8) in batches of 1-5
        than in larger ones, so a row's prediction would depend on how many episodes share its
        round. Paired, it depends on the row alone, and batched, resumed and sharded evaluations
        agree exactly. The network is small next to rendering the views it reads.
        """
        import torch

        ids, mask = self.tokenizer(list(instructions))
        views = torch.from_numpy(np.ascontiguousarray(views))
        actions, stop = [], []
        with torch.inference_mode():
            for i in range(len(views)):
                pair = [i, i]
                a, logits, s = self.model(views[pair].to(self.device), ids[pair].to(self.device),
                                          mask[pair].to(self.device))
                actions.append(most_likely_block(a, logits)[0].float().cpu().numpy())
                stop.append(float(torch.sigmoid(s[0].float())))
        m = self.recipe.model
        return (np.stack(actions) if actions else np.zeros((0, m.actions_per_block, m.action_dims), np.float32),
                np.asarray(stop, dtype=np.float64))

    def act(self, observation: Observation) -> np.ndarray:
        return self.act_batch([observation])[0]

    def act_batch(self, observations: Sequence[Observation]) -> list[np.ndarray]:
        

        if not observations:
            return []
        views = np.stack([self.views(o) for o in observations])
        normalized, stop = self.predict(views, [o.instruction for o in observations])
        physical = self.normalizer.decode_actions(normalized)
        out = []
        for block, p in zip(physical, stop):
            actions = np.zeros((HORIZON, 3))
            if p <= self.recipe.bc.stop_threshold:
                actions[: len(block)] = block
            out.append(actions)
        return out
