"""Samplers over the joint visual-action flow: the ODE for inference, the reverse SDE for Stage III.

Both take a velocity function ``fn(video_x, action_x, sigma_blocks) -> (v_video, v_action)`` with
``video_x [B, C, T', h, w]``, ``action_x [B, blocks * N_a, width]`` and ``sigma_blocks [B, 1 + blocks]``
(sigma_0 of block zero, then sigma_1..sigma_B), so they never depend on the DiT class. Sampling moves
every future block on the same grid (:func:`~wnm3d_cli.flow.schedule.inference_sigmas`).

Block zero. When ``video_block0`` (the VAE latent of the known current frame I_t, its ``F0`` latent
frames) is given, it replaces the first ``F0`` frames, is reported to ``fn`` with sigma_0 = 0, and is
written back after every step: it stays clean and carries no density. Without it, block zero is
sampled like the other blocks (sigma_0 = sigma_i).

Guidance. ``v = v_u + s (v_c - v_u)`` on the video branch, ``v_u`` from ``uncond_fn`` (the same model
with its conditions dropped). The action branch uses the conditional velocity unless
``guide_action=True``: DreamZero's joint sampler, which the paper's code follows (CFG 5 on the video
branch), steps the actions with the conditional action velocity. Scale 1 skips the unconditional call.

Reverse SDE (DanceGRPO form, see ``shared/REFERENCE.md``): with sigma > sigma' and
``dsigma = sigma' - sigma < 0``, ``x0_hat = x - sigma v``, ``s = -(x - (1 - sigma) x0_hat) / sigma^2``,

    mean = x + dsigma v - 0.5 eta^2 s dsigma,     std = eta sqrt(sigma - sigma'),

and ``log p(x') = reduce over event dims of [-(x' - mean)^2 / (2 std^2) - log std - 0.5 log 2 pi]``.
``reduction="sum"`` is the formula as written (the default); DanceGRPO's public code takes the
*mean* over event dims instead (``reduction="mean"``), which changes the scale of the density ratio
that the clip thresholds act on.

Eligible transitions. The grid is strictly decreasing, so every transition i = 0..steps-1 has
std > 0, the last one included: at sigma' = 0 the formula gives ``std = eta sqrt(sigma_{steps-1})``
(0.35 for the visual eta 0.70 at the paper's grid, where sigma_15 = 0.2498) and
``mean = x0_hat - 0.5 eta^2 eps_hat`` with ``eps_hat = (x - (1 - sigma) x0_hat) / sigma``, so the final
sample keeps a last Gaussian increment and the paper's strata may use all indices 0..15. With
``eta = 0`` the mean is exactly the ODE Euler step (the density is then undefined).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from ..errors import UserError

VelocityFn = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]
Reduction = Literal["sum", "mean"]
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def _grid(sigmas) -> list[float]:
    values = [float(s) for s in torch.as_tensor(sigmas).flatten()]
    if len(values) < 2:
        raise ValueError("a sampler grid needs at least two sigmas")
    if any(b >= a for a, b in zip(values, values[1:])) or values[-1] < 0.0:
        raise ValueError("sampler sigmas must be strictly decreasing and non-negative")
    return values


def _block0_frames(video_x: Tensor, video_block0: Tensor | None) -> int:
    if video_block0 is None:
        return 0
    f0 = video_block0.shape[2]
    if video_block0.shape[:2] != video_x.shape[:2] or video_block0.shape[3:] != video_x.shape[3:] \
            or f0 >= video_x.shape[2]:
        raise ValueError("video_block0 must be [B, C, F0, h, w] matching the video with F0 < T'")
    return f0


def _hold(video_x: Tensor, video_block0: Tensor | None) -> Tensor:
    if video_block0 is None:
        return video_x
    return torch.cat([video_block0.to(video_x.dtype), video_x[:, :, video_block0.shape[2]:]], dim=2)


def sigma_blocks_at(sigma: float, batch: int, blocks: int, *, hold_block0: bool,
                    dtype: torch.dtype = torch.float32, device=None) -> Tensor:
    """The ``[B, 1 + blocks]`` sigmas ``fn`` sees at grid point ``sigma`` (sigma_0 = 0 when held).

    At least float32 whatever the latent dtype: bf16 would round 0.9998 up to 1.
    """
    out = torch.full((batch, 1 + blocks), float(sigma), dtype=torch.promote_types(dtype, torch.float32),
                     device=device)
    if hold_block0:
        out[:, 0] = 0.0
    return out


def guided_velocity(fn: VelocityFn, video_x: Tensor, action_x: Tensor, sigma_blocks: Tensor, *,
                    cfg_scale: float = 1.0, uncond_fn: VelocityFn | None = None,
                    guide_action: bool = False) -> tuple[Tensor, Tensor]:
    """Classifier-free guided ``(v_video, v_action)``; the unconditional call is skipped at scale 1."""
    v_video, v_action = fn(video_x, action_x, sigma_blocks)
    if cfg_scale == 1.0:
        return v_video, v_action
    if uncond_fn is None:
        raise ValueError("classifier-free guidance with scale != 1 needs uncond_fn")
    u_video, u_action = uncond_fn(video_x, action_x, sigma_blocks)
    v_video = u_video + cfg_scale * (v_video - u_video)
    if guide_action:
        v_action = u_action + cfg_scale * (v_action - u_action)
    return v_video, v_action


def ode_sample(fn: VelocityFn, video_init: Tensor, action_init: Tensor, sigmas, *, blocks: int,
               cfg_scale: float = 1.0, uncond_fn: VelocityFn | None = None, guide_action: bool = False,
               video_block0: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Euler integration ``x_{i+1} = x_i + (sigma_{i+1} - sigma_i) v`` from ``sigmas[0]`` to ``sigmas[-1]``.

    ``video_init``/``action_init`` are the states at ``sigmas[0]`` (Gaussian noise for generation).
    """
    grid = _grid(sigmas)
    _block0_frames(video_init, video_block0)
    video, action = _hold(video_init, video_block0), action_init
    for sigma, sigma_next in zip(grid, grid[1:]):
        sb = sigma_blocks_at(sigma, video.shape[0], blocks, hold_block0=video_block0 is not None,
                             dtype=video.dtype, device=video.device)
        v_video, v_action = guided_velocity(fn, video, action, sb, cfg_scale=cfg_scale,
                                            uncond_fn=uncond_fn, guide_action=guide_action)
        video = _hold(video + (sigma_next - sigma) * v_video, video_block0)
        action = action + (sigma_next - sigma) * v_action
    return video, action


def _as_sigma(value, like: Tensor) -> Tensor:
    return torch.as_tensor(value, dtype=like.dtype, device=like.device)


def sde_mean_std(x: Tensor, v: Tensor, sigma, sigma_next, eta: float) -> tuple[Tensor, Tensor]:
    """Mean and std of one reverse-SDE transition from ``sigma`` to ``sigma_next`` (DanceGRPO form).

    ``sigma``/``sigma_next`` are floats or tensors broadcastable to ``x``; the std comes back in the
    same broadcastable shape (0-d for scalar sigmas).
    """
    s, s_next = _as_sigma(sigma, x), _as_sigma(sigma_next, x)
    if not bool((s > s_next).all()) or not bool((s_next >= 0).all()):
        raise ValueError("an SDE transition needs sigma > sigma_next >= 0")
    if eta < 0:
        raise ValueError("eta must be non-negative")
    dsigma = s_next - s
    x0_hat = x - s * v
    score = -(x - (1.0 - s) * x0_hat) / s.square()
    mean = x + dsigma * v - 0.5 * eta ** 2 * score * dsigma
    std = eta * torch.sqrt(s - s_next)
    return mean, std


def sde_step(x: Tensor, v: Tensor, sigma, sigma_next, eta: float,
             noise: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """``(x_next, mean, std)`` with ``x_next = mean + std * noise`` (``mean`` when noise is None)."""
    mean, std = sde_mean_std(x, v, sigma, sigma_next, eta)
    x_next = mean if noise is None else mean + std * noise
    return x_next, mean, std


def sde_log_prob(x_next: Tensor, mean: Tensor, std: Tensor, reduce_dims: Sequence[int] | None = None,
                 reduction: Reduction = "sum") -> Tensor:
    """Gaussian log-density of ``x_next`` elementwise, reduced over ``reduce_dims`` (default: all but 0)."""
    dtype = torch.promote_types(mean.dtype, torch.float32)  # densities in at least float32
    mean, x_next = mean.to(dtype), x_next.to(dtype)
    std = torch.broadcast_to(torch.as_tensor(std, device=mean.device).to(dtype), mean.shape)
    if not bool((std > 0).all()):
        raise ValueError("the SDE log-density needs std > 0 (eta > 0)")
    elementwise = -(x_next - mean).square() / (2.0 * std.square()) - torch.log(std) - _HALF_LOG_2PI
    dims = tuple(range(1, elementwise.ndim)) if reduce_dims is None else tuple(reduce_dims)
    if reduction == "sum":
        return elementwise.sum(dim=dims)
    if reduction == "mean":
        return elementwise.mean(dim=dims)
    raise ValueError("reduction must be 'sum' or 'mean'")


def joint_log_prob(video_next: Tensor, video_mean: Tensor, video_std: Tensor,
                   action_next: Tensor, action_mean: Tensor, action_std: Tensor, *, blocks: int,
                   action_dims: int = 3, block0_frames: int = 0,
                   reduction: Reduction = "sum") -> tuple[Tensor, Tensor]:
    """``(logp_video [B], logp_action [B, blocks])`` of one joint transition.

    The visual density runs over every event dim of the frames after the ``block0_frames`` held
    clean; the action density of chunk b runs over its ``N_a`` actions and only their first
    ``action_dims`` (deployed) dims, so padded dims never enter the policy ratio.
    """
    video_std = torch.broadcast_to(torch.as_tensor(video_std, dtype=video_mean.dtype, device=video_mean.device),
                                   video_mean.shape)
    f0 = block0_frames
    logp_video = sde_log_prob(video_next[:, :, f0:], video_mean[:, :, f0:], video_std[:, :, f0:],
                              (1, 2, 3, 4), reduction)
    batch, tokens, width = action_mean.shape
    if tokens % blocks or not 0 < action_dims <= width:
        raise ValueError("actions must split into equal blocks and action_dims must fit the width")
    action_std = torch.broadcast_to(torch.as_tensor(action_std, dtype=action_mean.dtype, device=action_mean.device),
                                    action_mean.shape)

    def chunks(t: Tensor) -> Tensor:
        return t.reshape(batch, blocks, tokens // blocks, width)[..., :action_dims]

    logp_action = sde_log_prob(chunks(action_next), chunks(action_mean), chunks(action_std), (2, 3), reduction)
    return logp_video, logp_action


@dataclass(frozen=True)
class JointTransition:
    """One recorded reverse-SDE transition: what Stage III replays and scores."""

    index: int  # zero-based transition index in the sampler grid
    sigma: float
    sigma_next: float
    sigma_blocks: Tensor  # [B, 1 + blocks], as given to the velocity function
    block0_frames: int  # leading latent frames held clean (excluded from the density)
    video_x: Tensor
    action_x: Tensor
    video_next: Tensor
    action_next: Tensor
    video_mean: Tensor
    action_mean: Tensor
    video_std: Tensor
    action_std: Tensor
    logp_video: Tensor  # [B]
    logp_action: Tensor  # [B, blocks]


def _check_eta(eta_video: float, eta_action: float) -> None:
    if eta_video <= 0 or eta_action <= 0:
        raise UserError("the SDE sampler needs eta_visual > 0 and eta_action > 0 for its log-densities")


def joint_sde_step(video_x: Tensor, action_x: Tensor, v_video: Tensor, v_action: Tensor, sigma: float,
                   sigma_next: float, *, eta_video: float, eta_action: float, noise_video: Tensor | None,
                   noise_action: Tensor | None, blocks: int, action_dims: int = 3, block0_frames: int = 0,
                   index: int = -1, sigma_blocks: Tensor | None = None,
                   reduction: Reduction = "sum") -> JointTransition:
    """One joint transition: video with ``eta_video``, actions with ``eta_action``, independent noise."""
    _check_eta(eta_video, eta_action)
    video_next, video_mean, video_std = sde_step(video_x, v_video, sigma, sigma_next, eta_video, noise_video)
    action_next, action_mean, action_std = sde_step(action_x, v_action, sigma, sigma_next, eta_action, noise_action)
    if block0_frames:
        held = video_x[:, :, :block0_frames]
        video_next = torch.cat([held, video_next[:, :, block0_frames:]], dim=2)
        video_mean = torch.cat([held, video_mean[:, :, block0_frames:]], dim=2)
    logp_video, logp_action = joint_log_prob(video_next, video_mean, video_std, action_next, action_mean,
                                             action_std, blocks=blocks, action_dims=action_dims,
                                             block0_frames=block0_frames, reduction=reduction)
    if sigma_blocks is None:
        sigma_blocks = sigma_blocks_at(sigma, video_x.shape[0], blocks, hold_block0=block0_frames > 0,
                                       dtype=video_x.dtype, device=video_x.device)
    return JointTransition(index, float(sigma), float(sigma_next), sigma_blocks, block0_frames, video_x, action_x,
                           video_next, action_next, video_mean, action_mean, video_std, action_std,
                           logp_video, logp_action)


@dataclass(frozen=True)
class SdeTrajectory:
    """A completed reverse-SDE sample and the transitions that were recorded."""

    video: Tensor
    action: Tensor
    sigmas: tuple[float, ...]
    transitions: tuple[JointTransition, ...]

    def transition(self, index: int) -> JointTransition:
        for t in self.transitions:
            if t.index == index:
                return t
        raise KeyError(f"transition {index} was not recorded")


def draw_sde_noises(steps: int, video_shape, action_shape, generator: torch.Generator | None = None,
                    dtype: torch.dtype = torch.float32, device=None) -> list[tuple[Tensor, Tensor]]:
    """``steps`` independent ``(noise_video, noise_action)`` standard-normal pairs, in order."""
    return [(torch.randn(tuple(video_shape), generator=generator, dtype=dtype, device=device),
             torch.randn(tuple(action_shape), generator=generator, dtype=dtype, device=device))
            for _ in range(steps)]


def sde_sample(fn: VelocityFn, video_init: Tensor, action_init: Tensor, sigmas,
               noises: Sequence[tuple[Tensor, Tensor]], *, blocks: int, eta_video: float, eta_action: float,
               action_dims: int = 3, cfg_scale: float = 1.0, uncond_fn: VelocityFn | None = None,
               guide_action: bool = False, video_block0: Tensor | None = None, intervene_at: int | None = None,
               branch_noise: tuple[Tensor, Tensor] | None = None, record: bool | Iterable[int] = True,
               reduction: Reduction = "sum") -> SdeTrajectory:
    """Run every transition of ``sigmas`` with the supplied exogenous noises.

    ``noises[i]`` drives transition i. A counterfactual branch passes the group's shared ``noises``
    and its own ``branch_noise`` for transition ``intervene_at``: branches then agree exactly up to
    and including the input of that transition and differ from its output on. ``record`` selects
    the transitions kept (True: all, False: none, or an iterable of indices). Call under
    ``torch.no_grad()`` when sampling for rewards; :func:`replay_log_prob` recomputes a transition's
    density with gradients.
    """
    _check_eta(eta_video, eta_action)
    grid = _grid(sigmas)
    steps = len(grid) - 1
    if len(noises) != steps:
        raise ValueError(f"{steps} transitions need {steps} noise pairs, got {len(noises)}")
    if (intervene_at is None) != (branch_noise is None):
        raise ValueError("intervene_at and branch_noise go together")
    if intervene_at is not None and not 0 <= intervene_at < steps:
        raise ValueError(f"intervene_at must be a transition index in [0, {steps})")
    keep = set(range(steps)) if record is True else set() if record is False else set(record)
    f0 = _block0_frames(video_init, video_block0)
    video, action = _hold(video_init, video_block0), action_init
    kept: list[JointTransition] = []
    for i, (sigma, sigma_next) in enumerate(zip(grid, grid[1:])):
        sb = sigma_blocks_at(sigma, video.shape[0], blocks, hold_block0=f0 > 0, dtype=video.dtype,
                             device=video.device)
        v_video, v_action = guided_velocity(fn, video, action, sb, cfg_scale=cfg_scale, uncond_fn=uncond_fn,
                                            guide_action=guide_action)
        noise_video, noise_action = branch_noise if i == intervene_at else noises[i]
        step = joint_sde_step(video, action, v_video, v_action, sigma, sigma_next, eta_video=eta_video,
                              eta_action=eta_action, noise_video=noise_video, noise_action=noise_action,
                              blocks=blocks, action_dims=action_dims, block0_frames=f0, index=i,
                              sigma_blocks=sb, reduction=reduction)
        if i in keep:
            kept.append(step)
        video, action = step.video_next, step.action_next
    return SdeTrajectory(video, action, tuple(grid), tuple(kept))


def replay_log_prob(fn: VelocityFn, transition: JointTransition, *, blocks: int, eta_video: float,
                    eta_action: float, action_dims: int = 3, cfg_scale: float = 1.0,
                    uncond_fn: VelocityFn | None = None, guide_action: bool = False,
                    reduction: Reduction = "sum") -> tuple[Tensor, Tensor]:
    """Density of a recorded transition's output under ``fn`` (the current policy), with gradients.

    The ratio ``exp(new - old)`` against ``transition.logp_*`` is the DanceGRPO policy ratio.
    """
    _check_eta(eta_video, eta_action)
    v_video, v_action = guided_velocity(fn, transition.video_x, transition.action_x, transition.sigma_blocks,
                                        cfg_scale=cfg_scale, uncond_fn=uncond_fn, guide_action=guide_action)
    video_mean, video_std = sde_mean_std(transition.video_x, v_video, transition.sigma, transition.sigma_next,
                                         eta_video)
    action_mean, action_std = sde_mean_std(transition.action_x, v_action, transition.sigma,
                                           transition.sigma_next, eta_action)
    return joint_log_prob(transition.video_next.detach(), video_mean, video_std, transition.action_next.detach(),
                          action_mean, action_std, blocks=blocks, action_dims=action_dims,
                          block0_frames=transition.block0_frames, reduction=reduction)


def counterfactual_sample(fn: VelocityFn, branch_fn: VelocityFn, video_init: Tensor, action_init: Tensor, sigmas,
                          noises: Sequence[tuple[Tensor, Tensor]], taus: Sequence[int],
                          branch_noises: Sequence[tuple[Tensor, Tensor]], *, branches: int, blocks: int,
                          eta_video: float, eta_action: float, action_dims: int = 3, cfg_scale: float = 1.0,
                          uncond_fn: VelocityFn | None = None, branch_uncond_fn: VelocityFn | None = None,
                          guide_action: bool = False, video_block0: Tensor | None = None,
                          reduction: Reduction = "sum") -> list[SdeTrajectory]:
    """Stage III's counterfactual groups: for each intervention ``taus[k]``, ``branches`` (H) samples per
    condition that share the initial latents and every exogenous increment but the one at ``taus[k]``.

    ``fn``/``uncond_fn`` take the N condition rows; ``branch_fn``/``branch_uncond_fn`` the same
    conditions tiled H times (row ``h * N + n`` is branch h of condition n, ``Tensor.repeat`` order).
    ``noises[i]`` ([N, ...] pairs) drives transition i of every branch except at ``taus[k]``, where
    ``branch_noises[k]`` ([H * N, ...]) does. Since the branches agree exactly before their
    intervention, the shared prefix of the trajectory is computed once per condition (the trunk,
    which every stratum branches off) and only the steps from ``taus[k]`` on run H times: row
    ``h * N + n`` of the k-th result equals ``sde_sample(..., intervene_at=taus[k],
    branch_noise=branch_noises[k][h * N + n])`` for condition n. Each result records its
    intervened transition only (the one Stage III replays).
    """
    _check_eta(eta_video, eta_action)
    grid = _grid(sigmas)
    steps = len(grid) - 1
    if len(noises) != steps:
        raise ValueError(f"{steps} transitions need {steps} noise pairs, got {len(noises)}")
    if len(branch_noises) != len(taus) or not all(0 <= t < steps for t in taus):
        raise ValueError("one branch-noise pair per intervention, each a transition index of the grid")
    if branches < 1:
        raise ValueError("branches must be positive")
    f0 = _block0_frames(video_init, video_block0)
    tile = lambda t: t.repeat(branches, *([1] * (t.ndim - 1)))  # noqa: E731

    def transition(velocity, uncond, video, action, i, noise_pair) -> JointTransition:
        sb = sigma_blocks_at(grid[i], video.shape[0], blocks, hold_block0=f0 > 0, dtype=video.dtype,
                             device=video.device)
        v_video, v_action = guided_velocity(velocity, video, action, sb, cfg_scale=cfg_scale, uncond_fn=uncond,
                                            guide_action=guide_action)
        return joint_sde_step(video, action, v_video, v_action, grid[i], grid[i + 1], eta_video=eta_video,
                              eta_action=eta_action, noise_video=noise_pair[0], noise_action=noise_pair[1],
                              blocks=blocks, action_dims=action_dims, block0_frames=f0, index=i, sigma_blocks=sb,
                              reduction=reduction)

    trunk: dict[int, tuple[Tensor, Tensor]] = {}
    video, action = _hold(video_init, video_block0), action_init
    for i in range(max(taus) + 1):
        trunk[i] = (video, action)
        if i < max(taus):
            step = transition(fn, uncond_fn, video, action, i, noises[i])
            video, action = step.video_next, step.action_next
    out = []
    for tau, branch_noise in zip(taus, branch_noises):
        video, action = (tile(x) for x in trunk[tau])
        kept = transition(branch_fn, branch_uncond_fn, video, action, tau, branch_noise)
        video, action = kept.video_next, kept.action_next
        for i in range(tau + 1, steps):
            step = transition(branch_fn, branch_uncond_fn, video, action, i, (tile(noises[i][0]), tile(noises[i][1])))
            video, action = step.video_next, step.action_next
        out.append(SdeTrajectory(video, action, tuple(grid), (kept,)))
    return out
