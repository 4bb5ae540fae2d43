"""The world-action flow-matching objective L_WA (paper eq. world_action_loss, Appendix A.3).

Layout. Visual latents are ``[B, C, T', h, w]`` with ``T' = F0 + blocks * F``: the first ``F0``
latent frames (1 at paper dims) are block zero V_0, then each future block owns ``F`` consecutive
latent frames (2 at paper dims). Actions are ``[B, blocks * N_a, width]`` tokens, block b holding
tokens ``N_a (b-1) .. N_a b - 1``. Per-block quantities (sigmas, weights) are ``[B, 1 + blocks]``:
column 0 for V_0, column b for visual block b *and* action block b.

Reduction. ``MSE_w`` is the mean over every element of the weighted squared error, each element
weighted by the ``w_k`` of its block. ``MSE_{w,M_a}`` follows the paper's sentence literally: the mask
sets the squared residuals of zero-padded action dimensions to zero *before the same weighting and
reduction*, so the mean still runs over all ``B * 32 * width`` elements (padded zeros included).
With 3 of 32 dims real that equals 3/32 of the mean over valid elements; ``action_reduction="valid"``
divides by the number of valid elements instead, for runs that want the other convention.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from torch import Tensor

from .schedule import timestep_weights, train_sigma


def add_noise(x_data: Tensor, eps: Tensor, sigma: Tensor) -> Tensor:
    """The linear path ``(1 - sigma) x_data + sigma eps``; ``sigma`` broadcasts against the data."""
    return (1.0 - sigma) * x_data + sigma * eps


def velocity_target(x_data: Tensor, eps: Tensor) -> Tensor:
    """Target velocity ``u = eps - x_data`` of the linear path (independent of sigma)."""
    return eps - x_data


def video_frame_values(block_values: Tensor, frames_per_block: int, block0_frames: int = 1) -> Tensor:
    """``[B, 1 + blocks]`` per-block values -> ``[B, F0 + blocks * F]`` per latent frame."""
    if block_values.ndim != 2 or block_values.shape[1] < 2:
        raise ValueError("block values must be [batch, 1 + blocks]")
    zero = block_values[:, :1].expand(-1, block0_frames)
    future = block_values[:, 1:].repeat_interleave(frames_per_block, dim=1)
    return torch.cat([zero, future], dim=1)


def action_token_values(block_values: Tensor, actions_per_block: int) -> Tensor:
    """``[B, 1 + blocks]`` per-block values -> ``[B, blocks * N_a]`` per action token (column 0 unused)."""
    if block_values.ndim != 2 or block_values.shape[1] < 2:
        raise ValueError("block values must be [batch, 1 + blocks]")
    return block_values[:, 1:].repeat_interleave(actions_per_block, dim=1)


def _frames_per_block(latent_frames: int, blocks: int, block0_frames: int) -> int:
    future = latent_frames - block0_frames
    if future <= 0 or future % blocks:
        raise ValueError(f"{latent_frames} latent frames do not split into {block0_frames} + {blocks} equal blocks")
    return future // blocks


def drop_conditions(batch_size: int, p: float, generator: torch.Generator | None = None, device=None) -> Tensor:
    """Bool ``[batch]``: True where a sample's conditions are replaced by the null condition.

    Training with this dropout (rate ``flow.cond_dropout``) is what makes an unconditional velocity
    available for classifier-free guidance at sampling time; the caller decides what is nulled.
    """
    if not 0.0 <= p < 1.0:
        raise ValueError("condition dropout must be in [0, 1)")
    return torch.rand(batch_size, generator=generator, device=device) < p


def world_action_loss(v_pred_video: Tensor, u_video: Tensor, w_video_blocks: Tensor,
                      v_pred_action: Tensor, u_action: Tensor, w_action_blocks: Tensor,
                      action_mask: Tensor, lambda_a: float = 1.0, *, block0_frames: int = 1,
                      action_reduction: Literal["all", "valid"] = "all") -> tuple[Tensor, dict[str, Tensor]]:
    """``MSE_w(video) + lambda_a MSE_{w,M_a}(action)`` and its two terms (detached).

    ``w_video_blocks`` is ``[B, 1 + blocks]`` (V_0 then blocks 1..B); ``w_action_blocks`` is
    ``[B, blocks]`` (action blocks 1..B; pass ``w[:, 1:]`` of the shared per-block weights).
    ``action_mask`` broadcasts against the actions (e.g. ``[width]``), nonzero on real dims.
    """
    if v_pred_video.shape != u_video.shape or v_pred_action.shape != u_action.shape:
        raise ValueError("predictions and targets must have the same shapes")
    batch, blocks = w_video_blocks.shape[0], w_video_blocks.shape[1] - 1
    if w_action_blocks.shape != (batch, blocks):
        raise ValueError("action weights must be [batch, blocks] matching the visual block weights")
    fpb = _frames_per_block(u_video.shape[2], blocks, block0_frames)
    if u_action.shape[1] % blocks:
        raise ValueError("action tokens do not split into equal blocks")
    apb = u_action.shape[1] // blocks

    w_frames = video_frame_values(w_video_blocks, fpb, block0_frames).to(u_video.dtype)
    sq_v = (v_pred_video - u_video).square() * w_frames[:, None, :, None, None]
    visual = sq_v.mean()

    w_tokens = w_action_blocks.repeat_interleave(apb, dim=1).to(u_action.dtype)
    mask = torch.broadcast_to(action_mask.to(u_action.dtype), u_action.shape)
    sq_a = (v_pred_action - u_action).square() * mask * w_tokens[:, :, None]
    if action_reduction == "all":
        action = sq_a.mean()
    elif action_reduction == "valid":
        action = sq_a.sum() / mask.sum().clamp_min(1.0)
    else:
        raise ValueError("action_reduction must be 'all' or 'valid'")
    total = visual + lambda_a * action
    return total, {"visual": visual.detach(), "action": action.detach()}


@dataclass(frozen=True)
class FlowBatch:
    """Noisy inputs, velocity targets, per-block sigmas and weights for one training batch."""

    video_noisy: Tensor  # [B, C, T', h, w]
    action_noisy: Tensor  # [B, blocks * N_a, width]
    video_target: Tensor  # eps_v - x_data
    action_target: Tensor  # eps_a - x_data
    indices: Tensor  # [B, 1 + blocks] training indices
    sigma_blocks: Tensor  # [B, 1 + blocks], what the DiT is given
    weight_blocks: Tensor  # [B, 1 + blocks] w_k; actions use [:, 1:]


def make_flow_batch(video_data: Tensor, action_data: Tensor, indices: Tensor, *, actions_per_block: int,
                    block0_frames: int = 1, shift: float = 5.0, T: int = 1000,
                    weights: Tensor | None = None, generator: torch.Generator | None = None) -> FlowBatch:
    """Noise a clean batch on the per-block schedule (independent visual and action noise).

    ``indices`` is ``[B, 1 + blocks]`` from :func:`~wnm3d_cli.flow.schedule.sample_block_indices`;
    visual block b and action block b read the same column, so they share sigma_b exactly. The noise
    is drawn on the generator's device (a CPU generator's seed gives the same noise whatever device
    the batch is on) and moved to the batch's.
    """
    indices = indices.to(video_data.device)
    blocks = indices.shape[1] - 1
    fpb = _frames_per_block(video_data.shape[2], blocks, block0_frames)
    if action_data.shape[1] != blocks * actions_per_block:
        raise ValueError("action tokens must be blocks * actions_per_block")
    if weights is None:
        weights = timestep_weights(shift, T)
    sigma_blocks = train_sigma(indices, shift, T, dtype=video_data.dtype)
    weight_blocks = weights.to(indices.device)[indices].to(video_data.dtype)
    noise_device = generator.device if generator is not None else video_data.device
    eps_v = torch.randn(video_data.shape, generator=generator, dtype=video_data.dtype, device=noise_device).to(video_data.device)
    eps_a = torch.randn(action_data.shape, generator=generator, dtype=action_data.dtype, device=noise_device).to(action_data.device)
    sv = video_frame_values(sigma_blocks, fpb, block0_frames)[:, None, :, None, None]
    sa = action_token_values(sigma_blocks, actions_per_block)[:, :, None].to(action_data.dtype)
    return FlowBatch(video_noisy=add_noise(video_data, eps_v, sv), action_noisy=add_noise(action_data, eps_a, sa),
                     video_target=velocity_target(video_data, eps_v), action_target=velocity_target(action_data, eps_a),
                     indices=indices, sigma_blocks=sigma_blocks, weight_blocks=weight_blocks)
