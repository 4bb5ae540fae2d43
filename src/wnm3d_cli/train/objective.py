"""The Stage I/II objective L_WA on a batch of loader samples (paper eq. world_action_loss).

Randomness (flow indices, noise, condition dropout) is drawn per sample from a generator seeded by
(seed, step, sample id): a batch's loss does not depend on how it is split across processes, so
DDP with any world size reproduces the single-process run with the same global batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..errors import UserError
from ..flow.loss import drop_conditions, make_flow_batch, world_action_loss
from ..flow.schedule import sample_block_indices, timestep_weights
from ..models.world_model import WorldActionModel
from ..recipe import Recipe


def frames_to_video(frames_uint8: Tensor) -> Tensor:
    """uint8 [B, T, H, W, 3] -> float [B, 3, T, H, W] in [-1, 1]."""
    return frames_uint8.permute(0, 4, 1, 2, 3).float().div(127.5).sub(1.0)


def frame_to_image(frame_uint8: Tensor) -> Tensor:
    """uint8 [B, H, W, 3] -> float [B, 3, H, W] in [-1, 1]."""
    return frame_uint8.permute(0, 3, 1, 2).float().div(127.5).sub(1.0)


def require_embedded_context(recipe: Recipe) -> None:
    """Refuse at once a recipe whose context comes from external encoders this version cannot run.

    ``model.context.kind = "umt5-clip"`` (the paper's) takes precomputed umT5 text embeddings and
    CLIP image tokens; nothing here computes or stores them yet, so training would otherwise build
    the full model and fail at its first batch."""
    if recipe.model.context.kind != "embedded":
        raise UserError(f"model.context.kind = {recipe.model.context.kind!r} needs precomputed umT5 and CLIP "
                        f"embeddings, which this version cannot produce yet; train with an embedded-context recipe")


def sample_generator(seed: int, step: int, sample_id: int) -> torch.Generator:
    g = torch.Generator()
    g.manual_seed((seed * 1_000_003 + step) * 1_000_033 + sample_id)
    return g


@dataclass
class Conditioning:
    prefix: Tensor
    context: object
    video_latents: Tensor


def encode_batch(model: WorldActionModel, batch: dict) -> Conditioning:
    """Frozen encodings (VAE latents of [I_t, future]) and the differentiable prefix and context.

    A batch from a per-frame cache (data/encoded_samples.py) carries ``video_latents`` and/or
    ``history_levels`` in place of the frames they come from: the same numbers, not recomputed.
    """
    if "video_latents" in batch:
        latents = batch["video_latents"].float()
    else:
        video = frames_to_video(torch.cat([batch["current"][:, None], batch["future"]], dim=1))
        latents = model.encode_video(video).float()  # flow targets stay fp32 under bf16 autocast
    if "history_levels" in batch:  # [B, K, L, H_s, W_s, 2C] -> the adapter's L levels
        prefix = model.prefix_from_features([lv.contiguous() for lv in batch["history_levels"].float().unbind(2)])
    else:
        prefix = model.encode_prefix(frames_to_video(batch["history"]))
    tokens, mask = model.tokenize(list(batch["instruction"]))
    context = model.encode_context(frame_to_image(batch["current"]), tokens, mask)
    return Conditioning(prefix, context, latents)


def world_action_objective(model: WorldActionModel, batch: dict, *, seed: int, step: int,
                           sample_ids: list[int]) -> tuple[Tensor, dict[str, float]]:
    recipe = model.recipe
    flow = recipe.flow
    cond = encode_batch(model, batch)
    actions = batch["actions"].float()
    weights = timestep_weights(flow.shift, flow.train_timesteps)
    parts, drops = [], []
    for i, sid in enumerate(sample_ids):
        g = sample_generator(seed, step, sid)
        indices = sample_block_indices(1, model.blocks, generator=g, T=flow.train_timesteps)
        parts.append(make_flow_batch(cond.video_latents[i : i + 1], actions[i : i + 1], indices,
                                     actions_per_block=model.actions_per_block, shift=flow.shift,
                                     T=flow.train_timesteps, weights=weights, generator=g))
        drops.append(drop_conditions(1, flow.cond_dropout, generator=g))
    cat = lambda name: torch.cat([getattr(p, name) for p in parts])  # noqa: E731
    context = cond.context.without_instruction(torch.cat(drops)) if flow.cond_dropout > 0 else cond.context
    v_video, v_action = model.velocity(cond.prefix, context, cat("video_noisy"), cat("action_noisy"), cat("sigma_blocks"))
    w = cat("weight_blocks")
    loss, terms = world_action_loss(v_video.float(), cat("video_target"), w, v_action.float(), cat("action_target"), w[:, 1:],
                                    batch["action_mask"][0], lambda_a=flow.action_loss_weight,
                                    action_reduction=flow.action_loss_reduction)
    return loss, {"visual_loss": float(terms["visual"]), "action_loss": float(terms["action"])}
