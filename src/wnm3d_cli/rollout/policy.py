"""The trained world-action model as a receding-horizon agent (paper 'Receding-Horizon Inference').

At replanning step t the agent sees the frames I_0..I_t of its own trajectory. It takes K frames
evenly spaced over the inclusive [I_0, I_t] (:func:`~wnm3d_cli.data.loader.history_indices`, the
rule the training samples follow), the current frame I_t and the instruction, and feeds them to
the model exactly as training does (:func:`~wnm3d_cli.train.objective.encode_batch`): prefix C_t
from the history, context G_t from I_t and the instruction, block zero V_0 = VAE(I_t) held clean.
The future visual latents and the 32 actions start from Gaussian noise and are sampled jointly by
the 16-step ODE with classifier-free guidance on the video branch (actions step with the
conditional velocity, as the world model documents, unless the recipe's ``flow.guide_actions``
guides them too; both branches run in one DiT call, :func:`paired_velocity_fns`). The 32
normalised actions are decoded with the checkpoint's own quantiles (eq.
app_action_denormalization); the harness executes the first 8 and applies the STOP rules.

The initial noise of every plan comes from a generator seeded by (inference seed, episode id,
replanning index), so a plan does not depend on which other episodes share its batch or shard.
"""

from __future__ import annotations

import hashlib
import itertools
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from ..data.loader import history_indices
from ..data.normalize import ActionNormalizer
from ..errors import UserError
from ..recipe import Recipe
from ..sim.episodes import Episode
from ..sim.scene import Scene
from .agents import POLICY_AGENT
from .harness import Observation

# CPU convolutions (the VAE on I_t, the image encoder) take other kernels for a batch of one, which
# round differently; from two rows up every row comes out bit-identical whatever the batch, so a
# single plan is computed in a batch of two and batched, resumed and sharded runs agree exactly.
MIN_ROWS = 2


# ---- checkpoint identity and validation (cheap: no weights are read) --------------------------


@dataclass(frozen=True)
class PolicySpec:
    """A checkpoint validated against the evaluation's recipe, before any weight is loaded."""

    path: Path
    recipe: Recipe  # the recipe the policy runs under (the caller's, if compatible, else the checkpoint's)
    checkpoint_recipe: Recipe
    config: dict[str, Any]
    config_sha256: str

    @property
    def identity(self) -> dict[str, Any]:
        """What names the checkpoint in a results folder's key (run.json)."""
        return {
            "path": str(self.path),
            "recipe_hash": self.config.get("recipe_hash"),
            "step": self.config.get("step"),
            "variant": self.config.get("variant"),
            "config_sha256": self.config_sha256,
        }


def inspect_policy(path: str | Path, recipe: Recipe | None = None, variant: str | None = None) -> PolicySpec:
    """Open and check a policy checkpoint; raises UserError for a missing, foreign or mismatched one.

    ``variant`` (``--variant``) must be the checkpoint's; ``recipe`` (``--recipe``), when given,
    must agree with the checkpoint's recipe on everything the weights depend on (model and frame
    size) and then supplies the evaluation and sampling settings; otherwise the checkpoint's recipe
    is used whole.
    """
    from ..train.checkpoint import check_compatible, open_checkpoint, require_world_model

    what = f"--policy {path}"
    ckpt = open_checkpoint(path)
    require_world_model(ckpt, what)
    try:
        ckpt_recipe = ckpt.recipe()
    except UserError as exc:
        raise UserError(f"{what}: its recipe.toml is invalid ({exc})") from None
    except (OSError, ValueError) as exc:
        raise UserError(f"{what}: its recipe.toml is unreadable ({exc})") from None
    if variant is not None and variant != ckpt_recipe.model.variant:
        raise UserError(f"{what} is a WNM-{ckpt_recipe.model.variant.upper()} checkpoint, "
                        f"not WNM-{variant.upper()} (--variant)")
    if recipe is not None:
        # the checkpoint names its variant: --variant only has to agree with it, never to repeat it
        recipe = recipe.with_variant(variant or ckpt_recipe.model.variant)
        check_compatible(ckpt_recipe, recipe, what)
    else:
        recipe = ckpt_recipe
    if recipe.model.context.kind != "embedded":
        raise UserError(f"{what} uses external umT5/CLIP context encoders (model.context.kind = "
                        f"'{recipe.model.context.kind}'); the policy runs the embedded context only")
    normalizer = ActionNormalizer.from_dict(ckpt.action_stats())
    m = recipe.model
    if normalizer.dims != m.action_dims or normalizer.width != m.action_width:
        raise UserError(f"{what}: action_stats.json has {normalizer.dims} dims of width {normalizer.width}, "
                        f"the model {m.action_dims} of width {m.action_width}")
    digest = hashlib.sha256((ckpt.path / "config.json").read_bytes()).hexdigest()[:16]
    return PolicySpec(ckpt.path.resolve(), recipe, ckpt_recipe, dict(ckpt.config), digest)


def check_device(device: str | None, flag: str = "--device") -> str | None:
    """A torch device string the policy can run on, or a UserError naming what is wrong (None passes)."""
    if device is None:
        return None
    try:
        parsed = torch.device(device)
    except (RuntimeError, ValueError, TypeError):
        raise UserError(f"{flag} {device!r} is not a torch device; use cpu, cuda or cuda:N") from None
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise UserError(f"{flag} {device}: CUDA is not available on this machine; use --device cpu")
        count = torch.cuda.device_count()
        if parsed.index is not None and parsed.index >= count:
            raise UserError(f"{flag} {device}: this machine has {count} CUDA device(s), cuda:0 to cuda:{count - 1}")
    elif parsed.type not in ("cpu", "mps"):
        raise UserError(f"{flag} {device!r}: only cpu and cuda devices are supported")
    elif parsed.type == "mps" and not torch.backends.mps.is_available():
        raise UserError(f"{flag} {device}: MPS is not available on this machine; use --device cpu")
    return device


def policy_device(shard_index: int = 0) -> str:
    """This worker's device: with torchrun on one node rank r drives GPU r (r mod the GPU count)."""
    if torch.cuda.is_available():
        return f"cuda:{shard_index % torch.cuda.device_count()}"
    return "cpu"


# ---- one batched planning call ------------------------------------------------------------


def noise_seed(seed: int, episode_id: str, replan: int) -> int:
    """The seed of one plan's initial noise: a function of (inference seed, episode, replanning step)."""
    digest = hashlib.sha256(f"wnm3d-policy/{seed}/{episode_id}/{replan}".encode()).digest()
    return int.from_bytes(digest[:8], "little") & ((1 << 63) - 1)


def decode_actions(normalizer: ActionNormalizer, normalized: np.ndarray) -> np.ndarray:
    """Physical (..., dims) actions from predicted normalised (..., width) ones.

    The deployed dims are clipped to [-1, 1] first, the range the training targets were clipped
    to (the paper writes the decoded prediction as an element of [-1, 1]^3), then eq.
    app_action_denormalization maps them back with the checkpoint's quantiles.
    """
    a = np.asarray(normalized, dtype=np.float64)[..., : normalizer.dims]
    return normalizer.denormalize(np.clip(a, -1.0, 1.0))


def paired_velocity_fns(model, prefix: torch.Tensor, context, cfg_scale: float, *, differentiable: bool = False):
    """``(fn, uncond_fn)`` as :meth:`WorldActionModel.guided_velocity_fns` gives them, with both
    branches computed in one DiT call over a doubled batch.

    ``differentiable=True`` runs the full model forward (:meth:`WorldActionModel.velocity`) with
    gradients instead of the cached no-grad sampler path: Stage III replays transitions with it.

    The conditional and unconditional conditions are stacked once (the unconditional half hides
    the instruction, exactly ``context.without_instruction()``); ``fn`` runs both halves and keeps
    the unconditional one for the ``uncond_fn`` call the sampler makes next with the same inputs.
    Each row sees only its own condition, so the velocities equal the two separate calls'; one call
    instead of two halves the per-op overhead that dominates small models (and kernel launches on a GPU).
    """
    from ..models.context import Context

    def velocity_fn(p, c):
        if differentiable:
            return lambda video_x, action_x, sigma_blocks: model.velocity(p, c, video_x, action_x, sigma_blocks)
        return model.velocity_fn(p, c)

    if cfg_scale == 1.0:
        return velocity_fn(prefix, context), None
    n = prefix.shape[0]
    bare = context.without_instruction()
    clip = None if context.clip is None else torch.cat([context.clip, bare.clip])
    both = Context(torch.cat([context.tokens, bare.tokens]), torch.cat([context.mask, bare.mask]),
                   context.instruction_start, clip)
    joint = velocity_fn(torch.cat([prefix, prefix]), both)
    kept: dict[str, Any] = {}

    def run(video_x, action_x, sigma_blocks):
        v, a = joint(torch.cat([video_x, video_x]), torch.cat([action_x, action_x]),
                     torch.cat([sigma_blocks, sigma_blocks]))
        return (v[:n], a[:n]), (v[n:], a[n:])

    def fn(video_x, action_x, sigma_blocks):
        cond, uncond = run(video_x, action_x, sigma_blocks)
        kept["inputs"], kept["uncond"] = (video_x, action_x, sigma_blocks), uncond
        return cond

    def uncond_fn(video_x, action_x, sigma_blocks):
        inputs = kept.pop("inputs", None)
        uncond = kept.pop("uncond", None)
        if inputs is not None and all(x is y for x, y in zip(inputs, (video_x, action_x, sigma_blocks))):
            return uncond
        return run(video_x, action_x, sigma_blocks)[1]

    return fn, uncond_fn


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
                 spec: PolicySpec | None = None):
        self.model = model.eval()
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
        from ..models.world_model import build_model
        from ..train.checkpoint import open_checkpoint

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
        return cls(model.to(device), normalizer, spec.recipe, device, spec)

    def _autocast(self):
        """The recipe's ``compute.precision``: by default bf16 autocast on CUDA, as training uses."""
        from ..train.parallel import autocast, resolve_precision

        return autocast(self.device, resolve_precision(self.recipe.compute.precision, self.device))

    def _noise(self, seeds: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor]:
        videos, actions = [], []
        for s in seeds:
            g = torch.Generator().manual_seed(int(s))
            videos.append(torch.randn(self.video_shape, generator=g))
            actions.append(torch.randn(self.action_shape, generator=g))
        return torch.stack(videos).to(self.device), torch.stack(actions).to(self.device)

    def plan(self, requests: Sequence[PlanRequest]) -> list[Plan]:
        """One joint sample per request, all in one batch; each depends only on its own request."""
        from ..flow.samplers import ode_sample
        from ..flow.schedule import inference_sigmas
        from ..train.objective import frame_to_image, frames_to_video

        if not requests:
            return []
        count = len(requests)
        if count < MIN_ROWS:  # see MIN_ROWS: a lone request is planned beside a copy of itself
            requests = list(requests) + [requests[0]] * (MIN_ROWS - count)
        flow, model = self.recipe.flow, self.model
        history = torch.from_numpy(np.stack([np.asarray(r.history, dtype=np.uint8) for r in requests]))
        current = torch.from_numpy(np.stack([np.asarray(r.current, dtype=np.uint8) for r in requests]))
        with torch.inference_mode(), self._autocast():
            prefix = model.encode_prefix(frames_to_video(history.to(self.device)))
            image = frame_to_image(current.to(self.device))
            tokens, mask = model.tokenize([r.instruction for r in requests])
            context = model.encode_context(image, tokens, mask)
            block0 = model.encode_current(image)
            video_init, action_init = self._noise([r.seed for r in requests])
            fn, uncond_fn = paired_velocity_fns(model, prefix, context, flow.cfg_scale)
            video, action = ode_sample(fn, video_init, action_init, inference_sigmas(flow.sample_steps, flow.shift),
                                       blocks=model.blocks, cfg_scale=flow.cfg_scale, uncond_fn=uncond_fn,
                                       guide_action=flow.guide_actions, video_block0=block0)
        normalized = action.float().cpu().numpy()
        latents = video.float().cpu()
        physical = decode_actions(self.normalizer, normalized)
        return [Plan(physical[i], normalized[i], latents[i]) for i in range(count)]

    def decode_video(self, latents: torch.Tensor) -> np.ndarray:
        """uint8 (T, H, W, 3) frames of one plan's latents: I_t reconstructed, then the 32 predicted."""
        with torch.inference_mode(), self._autocast():
            video = self.model.vae.decode(latents[None].to(self.device)).float()
        frames = ((video[0].clamp(-1.0, 1.0) + 1.0) * 127.5).round().to(torch.uint8)
        return frames.permute(1, 2, 3, 0).cpu().numpy()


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
