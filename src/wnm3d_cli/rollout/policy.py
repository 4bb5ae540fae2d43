"""The trained world-action model as a receding-horizon agent (paper 'Receding-Horizon Inference').

At replanning step t the agent sees the frames I_0..I_t of its own trajectory. It takes K frames
evenly spaced over the inclusive [I_0, I_t] (:func:`~wnm3d_cli.data.loader.history_indices`, the
rule the training samples follow), the current frame I_t and the instruction, and feeds them to
the model exactly as training does (:func:`~wnm3d_cli.train.objective.encode_batch`): prefix C_t
from the history, context G_t from I_t and the instruction, block zero V_0 = VAE(I_t) held clean.
The future visual latents and the 32 actions start from Gaussian noise and are sampled jointly by
the 16-step ODE with classifier-free guidance on the video branch (actions step with the
conditional velocity, as the world model documents, unless the recipe's ``flow.guide_actions``
guides them too; both branches run in one DiT call, ``WorldActionModel.paired_velocity_fns``). The 32
normalised actions are decoded with the checkpoint's own quantiles (eq.
app_action_denormalization); the harness executes the first 8 and applies the STOP rules.

The initial noise of every plan comes from a generator seeded by (inference seed, episode id,
replanning index), so a plan does not depend on which other episodes share its batch or shard.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..checkpoint import check_compatible, open_checkpoint
from ..compute import MIN_ROWS, autocast, resolve_precision
from ..data.loader import history_indices
from ..data.normalize import ActionNormalizer
from ..errors import UserError
from ..flow.samplers import ode_sample
from ..flow.schedule import inference_sigmas
from ..models.world_model import WorldActionModel, build_model, require_world_model
from ..recipe import Recipe
from ..seeding import digest_seed
from ..sim.scene import Scene
from ..tasks.episodes import Episode
from ..weights.context_encoders import ContextEncoders, EncoderFiles
from .harness import POLICY_AGENT, Observation

# ---- checkpoint identity and validation (cheap: no weights are read) --------------------------


@dataclass(frozen=True)
class PolicySpec:
    """A checkpoint validated against the evaluation's recipe, before any weight is loaded."""

    path: Path
    recipe: Recipe  # the recipe the policy runs under (the caller's, if compatible, else the checkpoint's)
    checkpoint_recipe: Recipe
    config: dict[str, Any]
    config_sha256: str
    encoder_files: EncoderFiles | None = None  # umT5 / CLIP files of a umt5-clip recipe (--weights DIR)

    @property
    def identity(self) -> dict[str, Any]:
        """What names the checkpoint in a results folder's key (run.json); under the umT5 / CLIP context
        also its encoder files, since other encoders give other plans."""
        identity = {
            "path": str(self.path),
            "recipe_hash": self.config.get("recipe_hash"),
            "step": self.config.get("step"),
            "variant": self.config.get("variant"),
            "config_sha256": self.config_sha256,
        }
        if self.encoder_files is not None:
            identity["context_encoders"] = self.encoder_files.identity()
        return identity


def inspect_policy(path: str | Path, recipe: Recipe | None = None, variant: str | None = None,
                   weights: Path | None = None) -> PolicySpec:
    """Open and check a policy checkpoint; raises UserError for a missing, foreign or mismatched one.

    ``variant`` (``--variant``) must be the checkpoint's; ``recipe`` (``--recipe``), when given,
    must agree with the checkpoint's recipe on everything the weights depend on (model and frame
    size) and then supplies the evaluation and sampling settings; otherwise the checkpoint's recipe
    is used whole. A umt5-clip policy computes each new observation's context with the frozen
    umT5 / CLIP encoders, which no checkpoint holds: ``weights`` (``--weights DIR``) is the root of
    the recipe's ``[weights]`` text_encoder / tokenizer / image_encoder files.
    """
    what = f"--policy {path}"
    ckpt = open_checkpoint(path)
    require_world_model(ckpt, what)
    ckpt_recipe = ckpt.recipe(what)
    if variant is not None and variant != ckpt_recipe.model.variant:
        raise UserError(f"{what} is a WNM-{ckpt_recipe.model.variant.upper()} checkpoint, "
                        f"not WNM-{variant.upper()} (--variant)")
    if recipe is not None:
        # the checkpoint names its variant: --variant only has to agree with it, never to repeat it
        recipe = recipe.with_variant(variant or ckpt_recipe.model.variant)
        check_compatible(ckpt_recipe, recipe, what)
    else:
        recipe = ckpt_recipe
    files = None
    if recipe.model.context.kind == "umt5-clip":
        if weights is None:
            raise UserError(f"{what} computes its context with umT5 / CLIP (model.context.kind = 'umt5-clip'): "
                            f"give --weights DIR holding the recipe's weights.text_encoder, tokenizer and image_encoder")
        files = EncoderFiles.from_recipe(recipe, Path(weights))
        files.check_exist()
    elif weights is not None:
        raise UserError(f"--weights names umT5 / CLIP encoder files; {what} trains its context encoders itself "
                        f"(model.context.kind = {recipe.model.context.kind!r})")
    normalizer = ActionNormalizer.from_dict(ckpt.action_stats())
    m = recipe.model
    if normalizer.dims != m.action_dims or normalizer.width != m.action_width:
        raise UserError(f"{what}: action_stats.json has {normalizer.dims} dims of width {normalizer.width}, "
                        f"the model {m.action_dims} of width {m.action_width}")
    return PolicySpec(ckpt.path.resolve(), recipe, ckpt_recipe, dict(ckpt.config), ckpt.config_digest(), files)


# ---- one batched planning call ------------------------------------------------------------


def noise_seed(seed: int, episode_id: str, replan: int) -> int:
    """The seed of one plan's initial noise: a function of (inference seed, episode, replanning step)."""
    return digest_seed(f"wnm3d-policy/{seed}/{episode_id}/{replan}", bits=63)


@dataclass(frozen=True)
class PlanRequest:
    history: np.ndarray  # uint8 (K, H, W, 3): I at history_indices(t, K); the last one is I_t
    current: np.ndarray  # uint8 (H, W, 3): I_t
    instruction: str
    seed: int  # noise_seed(...)


@dataclass(frozen=True)
class Plan:
    actions: np.ndarray  # (32, 3) physical local actions
    normalized: np.ndarray  # (32, width) float32, as sampled
    latents: torch.Tensor  # [C, T', h, w] float32 on the CPU: V_0 (held) then the predicted future


def _first_meta(model: torch.nn.Module) -> str | None:
    for name, t in itertools.chain(model.named_parameters(), model.named_buffers()):
        if t.is_meta:
            return name
    return None


class WnmPolicy:
    """A world-action model with its checkpoint's action statistics, ready to plan batches."""

    def __init__(self, model, normalizer: ActionNormalizer, recipe: Recipe, device: torch.device,
                 spec: PolicySpec | None = None, context_encoders: ContextEncoders | None = None):
        self.model = model.eval()
        # the umT5 / CLIP encoders of a umt5-clip recipe (the same code and rounding as `wnm3d encode-context`)
        self.context_encoders = context_encoders
        self._null_text = None  # umT5(""), computed once
        self._texts: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}  # umT5 of the instructions being replanned
        self.normalizer = normalizer
        self.recipe = recipe
        self.device = torch.device(device)
        self.spec = spec
        m = recipe.model
        self.history = m.history
        self.horizon = m.blocks * m.actions_per_block
        self.video_shape = (m.vae.latent_channels, *model.latent_shape)
        self.action_shape = (self.horizon, m.action_width)

    @classmethod
    def load(cls, spec: PolicySpec, device: str | torch.device | None = None) -> "WnmPolicy":
        """The weights of ``spec``'s checkpoint on ``device`` (default: CUDA if present, else CPU)."""
        device = torch.device(device if device is not None else ("cuda" if torch.cuda.is_available() else "cpu"))
        ckpt = open_checkpoint(spec.path)
        state = ckpt.state_dict()
        # Building on the meta device and assigning the stored tensors skips a random init of
        # every weight (minutes at paper scale); anything the file does not hold is built for real.
        model = build_model(spec.checkpoint_recipe, "meta")
        try:
            model.load_state_dict(state, strict=True, assign=True)
        except RuntimeError as exc:
            raise UserError(f"--policy {spec.path} does not fit its own recipe ({str(exc).splitlines()[0]})") from None
        if _first_meta(model) is not None:
            model = build_model(spec.checkpoint_recipe, "cpu", seed=0)
            model.load_state_dict(state, strict=True)
        normalizer = ActionNormalizer.from_dict(ckpt.action_stats())
        encoders = None if spec.encoder_files is None else ContextEncoders(spec.recipe, spec.encoder_files, device)
        return cls(model.to(device), normalizer, spec.recipe, device, spec, encoders)

    def _autocast(self):
        """The recipe's ``compute.precision``: by default bf16 autocast on CUDA, as training uses."""
        return autocast(self.device, resolve_precision(self.recipe.compute.precision, self.device))

    def _noise(self, seeds: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        videos, actions = [], []
        for s in seeds:
            g = torch.Generator().manual_seed(int(s))
            videos.append(torch.randn(self.video_shape, generator=g))
            actions.append(torch.randn(self.action_shape, generator=g))
        return torch.stack(videos).to(self.device), torch.stack(actions).to(self.device)

    def _context(self, image: torch.Tensor, instructions: list[str]):
        """G_t: the embedded encoders, or umT5 / CLIP computed for these (new) episodes as encode-context does."""
        model = self.model
        if model.embedded_context:
            tokens, mask = model.tokenize(instructions)
            return model.encode_context(image, tokens, mask)
        enc = self.context_encoders
        if enc is None:
            raise UserError("a umt5-clip policy needs its umT5 / CLIP encoder files (--weights DIR: the recipe's "
                            "[weights] text_encoder, tokenizer, image_encoder)")
        # outside autocast: the encoders run in their own precision, as `wnm3d encode-context` runs them
        with torch.autocast(self.device.type, enabled=False):
            if self._null_text is None:
                self._null_text = tuple(t.to(self.device) for t in enc.null_text())
            new = list(dict.fromkeys(t for t in instructions if t not in self._texts))
            if new:
                embeddings, masks = enc.encode_instructions(new)
                self._texts.update((t, (e.to(self.device), m.to(self.device))) for t, e, m in zip(new, embeddings, masks))
            clip = enc.encode_frames(image.float()).to(self.device)
        # only this call's instructions stay: at paper scale one is 8 MB, and finished episodes do not come back
        self._texts = {t: self._texts[t] for t in instructions}
        text = torch.stack([self._texts[t][0] for t in instructions])
        mask = torch.stack([self._texts[t][1] for t in instructions])
        return model.encode_context(text_embeddings=text, text_mask=mask, clip_tokens=clip,
                                    null_text_embeddings=self._null_text[0], null_text_mask=self._null_text[1])

    def plan(self, requests: Sequence[PlanRequest]) -> list[Plan]:
        """One joint sample per request, all in one batch; each depends only on its own request."""
        if not requests:
            return []
        count = len(requests)
        if count < MIN_ROWS:  # see MIN_ROWS: a lone request is planned beside a copy of itself
            requests = list(requests) + [requests[0]] * (MIN_ROWS - count)
        flow, model = self.recipe.flow, self.model
        history = torch.from_numpy(np.stack([np.asarray(r.history, dtype=np.uint8) for r in requests]))
        current = torch.from_numpy(np.stack([np.asarray(r.current, dtype=np.uint8) for r in requests]))
        with torch.inference_mode(), self._autocast():
            prefix = model.encode_prefix(model.frames_to_video(history.to(self.device)))
            image = model.frame_to_image(current.to(self.device))
            context = self._context(image, [r.instruction for r in requests])
            block0 = model.encode_current(image)
            video_init, action_init = self._noise([r.seed for r in requests])
            fn, uncond_fn = model.paired_velocity_fns(prefix, context, flow.cfg_scale)
            video, action = ode_sample(fn, video_init, action_init, inference_sigmas(flow.sample_steps, flow.shift),
                                       blocks=model.blocks, cfg_scale=flow.cfg_scale, uncond_fn=uncond_fn,
                                       guide_action=flow.guide_actions, video_block0=block0)
        normalized = action.float().cpu().numpy()
        latents = video.float().cpu()
        physical = self.normalizer.decode_actions(normalized)
        return [Plan(physical[i], normalized[i], latents[i]) for i in range(count)]

    def decode_video(self, latents: torch.Tensor) -> np.ndarray:
        """uint8 (T, H, W, 3) frames of one plan's latents: I_t reconstructed, then the 32 predicted."""
        with torch.inference_mode(), self._autocast():
            video = self.model.vae.decode(latents[None].to(self.device)).float()
        return WorldActionModel.video_to_frames(video)[0].cpu().numpy()


# ---- the agent --------------------------------------------------------------------------------


@dataclass
class PlanRecord:
    replan: int
    t: int  # index of I_t in the trajectory
    plan: Plan


@dataclass
class PolicyTimes:
    """Seconds spent gathering frames (rendering) and in the model (encoders + sampler)."""

    frames_s: float = 0.0
    model_s: float = 0.0
    plans: int = 0
    calls: int = 0


class PolicyAgent:
    """Plans with a :class:`WnmPolicy`. It keeps no per-episode state (the noise is a function of
    the episode id and replanning index), so one instance serves a whole batch of episodes and
    :meth:`act_batch` plans all of them in one model call."""

    name = POLICY_AGENT

    def __init__(self, policy: WnmPolicy, seed: int, record: Sequence[str] = ()):
        self.policy = policy
        self.seed = int(seed)
        self.record = frozenset(record)  # episode ids whose plans are kept (videos)
        self.records: dict[str, list[PlanRecord]] = {}
        self.times = PolicyTimes()

    def reset(self, episode: Episode, scene: Scene, rng: np.random.Generator) -> None:
        if episode.episode_id in self.record:
            self.records[episode.episode_id] = []

    def frame_indices(self, observation: Observation) -> np.ndarray:
        """Trajectory indices of the K history frames at this step (the last is I_t)."""
        return history_indices(len(observation.frames) - 1, self.policy.history)

    def request(self, observation: Observation) -> PlanRequest:
        history = observation.frames.get(self.frame_indices(observation))
        return PlanRequest(history, history[-1], observation.instruction,
                           noise_seed(self.seed, observation.episode_id, observation.replan))

    def act(self, observation: Observation) -> np.ndarray:
        return self.act_batch([observation])[0]

    def act_batch(self, observations: Sequence[Observation]) -> list[np.ndarray]:
        tic = time.perf_counter()
        requests = [self.request(o) for o in observations]
        mid = time.perf_counter()
        plans = self.policy.plan(requests)
        self.times.frames_s += mid - tic
        self.times.model_s += time.perf_counter() - mid
        self.times.plans += len(plans)
        self.times.calls += 1
        for o, p in zip(observations, plans):
            if o.episode_id in self.records:
                self.records[o.episode_id].append(PlanRecord(o.replan, len(o.frames) - 1, p))
        return [p.actions.copy() for p in plans]

    def take_records(self, episode_id: str) -> list[PlanRecord]:
        return self.records.pop(episode_id, [])


def load_policy_agent(spec: PolicySpec, seed: int, device: str | torch.device | None = None,
                      record: Sequence[str] = ()) -> PolicyAgent:
    return PolicyAgent(WnmPolicy.load(spec, device), seed, record)
