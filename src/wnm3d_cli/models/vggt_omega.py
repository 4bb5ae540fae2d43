"""VGGT-Omega's aggregator: the frozen encoder of the paper's 3D history prefix, written from its public
architecture description so that the user's ``vggt_omega_1b_512.pt`` loads into it (``weights/vggt.py``).

Why a second encoder beside :mod:`.geometry`: the project's own VGGT-style network patches each view
with one strided convolution and has no DINOv3 backbone, so no public checkpoint fits it. This module
has VGGT-Omega's structure and the checkpoint's names (``aggregator.*``), at any size: the recipe's
``model.geometry`` fields give the full model (the defaults, ``recipes/paper.toml``) or a small one
with the same structure (the tests). WNM-3D takes only the aggregator; VGGT-Omega's camera, dense and
text-alignment heads are not built.

Structure (``kind = "vggt-omega"``):

- ``patch_embed``: a DINOv3 ViT (ViT-L/16 at full size: ``patch_embed_depth`` = 24 blocks of
  ``width`` / ``heads``, a class token and ``storage_tokens`` = 4 storage tokens before the patches,
  DINOv3's axial RoPE on the patches). Its final-normed patch tokens are a view's patch tokens; the
  class and storage tokens are dropped.
- Every view's tokens are ``[camera | registers | patches]`` (1 + ``registers`` + H_s*W_s, patches from
  index 17 at full size); ``camera_token`` / ``register_token`` hold index 0 for view 0 and index 1 for
  every other view (VGGT's reference-view convention).
- ``depth`` pairs of blocks: ``frame_blocks.{i}`` attends within one view, with RoPE on the patch
  tokens only; ``inter_frame_blocks.{i}`` attends across the K views without RoPE. In the
  ``register_blocks`` (2, 6, 9, 14, 20) only the camera and register tokens of all views attend to
  each other, and the patch tokens pass the block unchanged.
- Cached layer i (``levels``: 4, 11, 17, 23) is ``concat(frame output, inter-frame output)``,
  ``[B, K, 1 + R + H_s*W_s, 2 * width]``; its patch tokens are the adapter's level grid
  ``[B, K, H_s, W_s, 2 * width]`` (``[B, 33, 32, 32, 2048]`` in the paper).

Every block: pre-LayerNorm (eps 1e-5) attention and GELU MLP (ratio 4), each scaled by a LayerScale
(``ls1.gamma`` / ``ls2.gamma``); the fused ``qkv`` carries a ``bias_mask`` buffer that zeroes the key
third of its bias; the aggregator's blocks (not DINOv3's) LayerNorm q and k per head. RoPE is axial:
a head's channels split in a row half and a column half, each rotated rotate-half style by the angle
2 pi c / period, with patch centres c in [-1, 1] (scaled by the longer grid side) and the
``rope_embed.periods`` buffer (100 ** (2 i / (head_dim / 2)), i < head_dim / 4). Both the ``bias_mask``
and ``periods`` buffers are in the checkpoint, so what it holds is what runs.

Inputs are RGB in [0, 1], resized bicubically to ``image_size`` square (:func:`prepare_vggt_omega_input`,
as the paper resizes its 160x320 history to 512x512); the ImageNet mean and std are applied inside,
as VGGT-Omega's aggregator does.

Caching: the inter-frame blocks mix the K views from the first pair on, so a view's cached layers
depend on every other view of the history, and on which view is view 0. A per-frame cache of them
(``data/frame_cache.py``, valid for the embedded encoder with ``cross_view = false``) would be wrong
here: the paper path runs the encoder over each sample's K history views together
(``WorldActionModel.prefix_features``). Only the DINOv3 patch tokens are a function of one frame.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import UserError
from ..recipe import GeometryConfig
from .geometry import GeometryOutput, LayerScale, LevelGridEncoder, Mlp, PatchEmbed, channels_first_frames

ROPE_BASE = 100.0  # DINOv3's and VGGT-Omega's RoPE base
LAYER_SCALE_INIT = 1e-5
NORM_EPS = 1e-5
MLP_RATIO = 4.0
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class MaskedBiasLinear(nn.Linear):
    """DINOv3's fused q/k/v projection: the key third of its bias is multiplied by a stored ``bias_mask``
    (zero when built), a buffer rather than a constant because the checkpoint holds it."""

    def __init__(self, dim: int, out: int) -> None:
        super().__init__(dim, out)
        mask = torch.ones(out)
        mask[out // 3: 2 * out // 3] = 0.0
        self.register_buffer("bias_mask", mask)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.linear(x, self.weight, self.bias * self.bias_mask.to(self.bias.dtype))


class AxialRope(nn.Module):
    """Axial RoPE of a patch grid; ``periods`` is a buffer (the checkpoint holds it), so its values are the file's."""

    def __init__(self, head_dim: int) -> None:
        super().__init__()
        quarter = head_dim // 4
        self.register_buffer("periods", ROPE_BASE ** (2 * torch.arange(quarter, dtype=torch.float32) / (head_dim // 2)))

    def tables(self, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(sin, cos), each [h*w, head_dim] float32: row angles then column angles, the pair repeated."""
        side = max(h, w)
        rows = (torch.arange(h, device=self.periods.device, dtype=torch.float32) + 0.5) / side * 2 - 1
        cols = (torch.arange(w, device=self.periods.device, dtype=torch.float32) + 0.5) / side * 2 - 1
        centres = torch.stack(torch.meshgrid(rows, cols, indexing="ij"), dim=-1).reshape(h * w, 2)
        angles = (2 * math.pi * centres[:, :, None] / self.periods.float()).reshape(h * w, -1)
        angles = torch.cat([angles, angles], dim=-1)
        return angles.sin(), angles.cos()


def rotate(x: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Rotate the patch tokens (the last ``len(table)`` of [N, heads, L, D]); the tokens before them (camera and
    registers, or class and storage) have no grid position and stay as they are. In float32, as VGGT-Omega
    rotates, so bf16 autocast does not round the angles."""
    sin, cos = tables
    n = sin.shape[0]
    head, tail = x[..., : x.shape[-2] - n, :], x[..., x.shape[-2] - n:, :].float()
    half = tail.shape[-1] // 2
    turned = torch.cat([-tail[..., half:], tail[..., :half]], dim=-1)
    return torch.cat([head, (tail * cos + turned * sin).to(x.dtype)], dim=-2)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, qk_norm: bool) -> None:
        super().__init__()
        self.heads = heads
        self.qkv = MaskedBiasLinear(dim, 3 * dim)
        if qk_norm:
            self.q_norm = nn.LayerNorm(dim // heads, eps=NORM_EPS)
            self.k_norm = nn.LayerNorm(dim // heads, eps=NORM_EPS)
        else:
            self.q_norm = self.k_norm = None
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        n, length, dim = x.shape
        q, k, v = self.qkv(x).view(n, length, 3, self.heads, dim // self.heads).permute(2, 0, 3, 1, 4)
        if self.q_norm is not None:
            q, k = self.q_norm(q), self.k_norm(k)
        if rope is not None:
            q, k = rotate(q, rope), rotate(k, rope)
        y = F.scaled_dot_product_attention(q, k, v)
        return self.proj(y.transpose(1, 2).reshape(n, length, dim))


class Block(nn.Module):
    def __init__(self, dim: int, heads: int, qk_norm: bool) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=NORM_EPS)
        self.attn = Attention(dim, heads, qk_norm)
        self.ls1 = LayerScale(dim, LAYER_SCALE_INIT)
        self.norm2 = nn.LayerNorm(dim, eps=NORM_EPS)
        self.mlp = Mlp(dim, int(dim * MLP_RATIO))
        self.ls2 = LayerScale(dim, LAYER_SCALE_INIT)

    def forward(self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x), rope))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DinoPatchEmbed(nn.Module):
    """DINOv3 ViT as VGGT-Omega's patch embedding: images [N, 3, S, S] (normalised) -> patch tokens [N, H_s*W_s, C]."""

    def __init__(self, cfg: GeometryConfig) -> None:
        super().__init__()
        c = cfg.width
        self.patch_size = cfg.patch_size
        self.patch_embed = PatchEmbed(cfg.patch_size, c)
        self.cls_token = nn.Parameter(torch.randn(1, 1, c) * 0.02)
        self.storage_tokens = nn.Parameter(torch.randn(1, cfg.storage_tokens, c) * 0.02)
        self.mask_token = nn.Parameter(torch.zeros(1, c))  # masked-image training only; kept for the names
        self.rope_embed = AxialRope(c // cfg.heads)
        self.blocks = nn.ModuleList(Block(c, cfg.heads, qk_norm=False) for _ in range(cfg.patch_embed_depth))
        self.norm = nn.LayerNorm(c, eps=NORM_EPS)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        patches = self.patch_embed(images)
        n = patches.shape[0]
        x = torch.cat([self.cls_token.expand(n, -1, -1), self.storage_tokens.expand(n, -1, -1), patches], dim=1)
        rope = self.rope_embed.tables(images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size)
        for block in self.blocks:
            x = block(x, rope)
        return self.norm(x)[:, x.shape[1] - patches.shape[1]:]


def _per_view(token: torch.Tensor, b: int, k: int) -> torch.Tensor:
    """[1, 2, n, C] -> [B*K, n, C]: index 0 for view 0, index 1 for views 1..K-1."""
    first = token[:, :1].expand(b, 1, *token.shape[2:])
    others = token[:, 1:].expand(b, k - 1, *token.shape[2:])
    return torch.cat([first, others], dim=1).reshape(b * k, *token.shape[2:])


class Aggregator(nn.Module):
    """images [B, K, 3, S, S] in [0, 1] -> {cached layer: [B, K, 1 + R + H_s*W_s, 2C]}."""

    def __init__(self, cfg: GeometryConfig) -> None:
        super().__init__()
        c = cfg.width
        self.patch_size = cfg.patch_size
        self.patch_token_start = 1 + cfg.registers
        self.register_blocks = frozenset(cfg.register_blocks)
        self.patch_embed = DinoPatchEmbed(cfg)
        self.rope_embed = AxialRope(c // cfg.heads)
        self.frame_blocks = nn.ModuleList(Block(c, cfg.heads, qk_norm=True) for _ in range(cfg.depth))
        self.inter_frame_blocks = nn.ModuleList(Block(c, cfg.heads, qk_norm=True) for _ in range(cfg.depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, c) * 1e-3)
        self.register_token = nn.Parameter(torch.randn(1, 2, cfg.registers, c) * 1e-3)

    def embed(self, images: torch.Tensor) -> torch.Tensor:
        """[B, K, 3, S, S] in [0, 1] -> every view's first tokens [B, K, P, C] (the per-view part)."""
        b, k, _, h, w = images.shape
        # constants, not buffers: the checkpoint does not hold them
        mean, std = (images.new_tensor(v).view(1, 1, 3, 1, 1) for v in (IMAGENET_MEAN, IMAGENET_STD))
        patches = self.patch_embed(((images - mean) / std).reshape(b * k, 3, h, w))
        tokens = torch.cat([_per_view(self.camera_token, b, k), _per_view(self.register_token, b, k), patches], dim=1)
        return tokens.view(b, k, *tokens.shape[1:])

    def frame(self, tokens: torch.Tensor, i: int, rope: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        b, k, p, c = tokens.shape
        return self.frame_blocks[i](tokens.reshape(b * k, p, c), rope).view(b, k, p, c)

    def inter_frame(self, tokens: torch.Tensor, i: int) -> torch.Tensor:
        """Block i across views: every token of every view, or in a register block the camera and
        register tokens of every view while the patch tokens pass unchanged."""
        b, k, p, c = tokens.shape
        if i not in self.register_blocks:
            return self.inter_frame_blocks[i](tokens.reshape(b, k * p, c)).view(b, k, p, c)
        s = self.patch_token_start
        special = self.inter_frame_blocks[i](tokens[:, :, :s].reshape(b, k * s, c)).view(b, k, s, c)
        return torch.cat([special, tokens[:, :, s:]], dim=2)

    def forward(self, images: torch.Tensor, keep: set[int]) -> dict[int, torch.Tensor]:
        h, w = images.shape[-2] // self.patch_size, images.shape[-1] // self.patch_size
        rope = self.rope_embed.tables(h, w)
        tokens = self.embed(images)
        out: dict[int, torch.Tensor] = {}
        for i in range(len(self.frame_blocks)):
            if i > max(keep, default=-1):
                break
            frame_out = self.frame(tokens, i, rope)
            tokens = self.inter_frame(frame_out, i)
            if i in keep:
                out[i] = torch.cat([frame_out, tokens], dim=-1)
        return out


def check_config(cfg: GeometryConfig) -> None:
    """What VGGT-Omega's structure needs of ``model.geometry`` (one line each)."""
    g = "model.geometry"
    if cfg.image_size % cfg.patch_size:
        raise UserError(f"{g}.image_size {cfg.image_size} must be a multiple of patch_size {cfg.patch_size}")
    if cfg.width % cfg.heads or (cfg.width // cfg.heads) % 4:
        raise UserError(f"{g}.width {cfg.width} must split into {cfg.heads} heads of a multiple of 4 channels "
                        "(axial RoPE rotates a row and a column half in pairs)")
    if not cfg.levels or list(cfg.levels) != sorted(set(cfg.levels)) or not 0 <= cfg.levels[0] <= cfg.levels[-1] < cfg.depth:
        raise UserError(f"{g}.levels must be increasing block indices in [0, {cfg.depth}), got {list(cfg.levels)}")
    blocks = list(cfg.register_blocks)
    if blocks != sorted(set(blocks)) or any(not 0 <= i < cfg.depth for i in blocks):
        raise UserError(f"{g}.register_blocks must be increasing block indices in [0, {cfg.depth}), got {blocks}")
    if cfg.registers < 0 or cfg.storage_tokens < 0 or cfg.patch_embed_depth < 0:
        raise UserError(f"{g}.registers, storage_tokens and patch_embed_depth must be non-negative")
    if not cfg.cross_view:
        raise UserError(f"{g}.cross_view = false is the embedded encoder's per-view mode; VGGT-Omega's "
                        "inter-frame blocks attend across views (kind = \"vggt-omega\" needs cross_view = true)")


class VggtOmegaEncoder(LevelGridEncoder):
    """VGGT-Omega's aggregator as the frozen geometry encoder: [B, K, 3, S, S] in [0, 1] -> level grids.

    The same interface as :class:`~.geometry.GeometryEncoder` where the model uses it (``grid``,
    ``level_dims``, ``prepare``, ``forward(frames, heads=False).levels``); it has no pretraining heads.
    """

    def __init__(self, cfg: GeometryConfig) -> None:
        check_config(cfg)
        super().__init__(cfg)
        self.aggregator = Aggregator(cfg)

    def prepare(self, frames) -> torch.Tensor:
        return prepare_vggt_omega_input(frames, self.cfg.image_size)

    def tokens(self, frames: torch.Tensor) -> list[torch.Tensor]:
        """The cached layers the recipe selects, each [B, K, 1 + R + H_s*W_s, 2C] (camera, registers, patches)."""
        s = self.cfg.image_size
        if frames.dim() != 5 or tuple(frames.shape[2:]) != (3, s, s):
            raise UserError(f"VGGT-Omega input must be [B, K, 3, {s}, {s}] in [0, 1], got {tuple(frames.shape)}")
        out = self.aggregator(frames, set(self.levels_idx))
        return [out[i] for i in self.levels_idx]

    def forward(self, frames: torch.Tensor, heads: bool = False) -> GeometryOutput:
        """Patch tokens (from index 1 + R) of each cached layer as grids [B, K, H_s, W_s, 2C]."""
        if heads:
            raise UserError("VGGT-Omega's camera and dense heads are not part of WNM-3D (only its aggregator is)")
        b, k = frames.shape[:2]
        start, (hs, ws) = self.aggregator.patch_token_start, self.grid
        return GeometryOutput(levels=[t[:, :, start:].reshape(b, k, hs, ws, self.level_dim) for t in self.tokens(frames)])

    def view_levels(self, views: torch.Tensor, reference: bool) -> torch.Tensor:
        raise UserError("VGGT-Omega's features depend on every view of the history; they have no per-view form")


def prepare_vggt_omega_input(frames, size: int) -> torch.Tensor:
    """History frames -> VGGT-Omega's input [..., 3, size, size] in [0, 1].

    uint8 RGB ``[..., H, W, 3]`` (the simulator's layout) is divided by 255, a float ``[..., 3, H, W]``
    in [-1, 1] (the backbone's) mapped to [0, 1]; frames are then resized (not cropped) bicubically with
    antialiasing (PIL's filter, which VGGT-Omega's loader uses; PIL rounds to uint8 after resizing, this
    does not) and clamped to [0, 1].
    """
    x = channels_first_frames(frames)
    x = x.float() / 255.0 if x.dtype == torch.uint8 else (x.float() + 1.0) * 0.5
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:]).contiguous()
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False, antialias=True)
    return x.clamp(0.0, 1.0).reshape(*lead, 3, size, size)

