"""The project's own feed-forward multi-view geometry encoder, in VGGT's structure (the embedded kind).

Each of the K views is cut into `patch_size` patches by a strided convolution; every view's token
sequence is ``[camera | registers | patches]``. The aggregator then runs `depth` pairs of blocks:
a *frame* block (attention within one view's tokens) followed by a *global* block (attention over
all K views' tokens). The output of pair i is ``concat(frame_out_i, global_out_i)`` (width
2 * width), as in VGGT; the `levels` pairs named by the recipe are exposed to the adapter as patch
grids ``[B, K, H_s, W_s, 2 * width]``.

Positions: 2-D rotary embeddings (RoPE-2D, VGGT's frequency 100) on queries and keys, with the
camera and register tokens at position (0, 0) and patch (r, c) at (r + 1, c + 1); there is no
learned absolute position embedding. Views are otherwise exchangeable: the only view identity is
that view 0 takes the "first" camera/register tokens and views 1..K-1 share the "other" ones
(VGGT's reference-frame convention), so permuting views 1..K-1 permutes their outputs.

Per-view mode (``model.geometry.cross_view = false``, the embedded recipes): the global blocks keep
their weights but attend within each view, so a view's features are a function of its own frame
and of its role (view 0 or not). That is what lets ``wnm3d encode-frames`` cache them per frame;
views meet only in the camera head (pretraining) and, downstream, in the trainable adapter.
VGGT-Omega (``paper``, :mod:`.vggt_omega`) attends across views and so is not cached per frame.

Pretraining heads (the encoder is frozen afterwards):
- depth: a DPT head over the four selected levels predicting log-depth per pixel (depth = exp).
- camera: a small transformer trunk over the K camera tokens of the last block, predicting the
  planar pose of each view relative to view 0 as ``(dx, dy, sin dyaw, cos dyaw)``: (dx, dy) is
  view k's camera position in view 0's local frame (+x forward, +y left, metres, the conventions
  of ``sim/geometry.py``) and dyaw = yaw_k - yaw_0. View 0's pose is identity by definition and is
  set so, not predicted.

Names follow the vggt code (``aggregator.patch_embed.proj``, ``aggregator.camera_token``,
``aggregator.frame_blocks.{i}.attn.qkv``, ``ls1.gamma``, ``depth_head.scratch.refinenet1``, ...). This is
``model.geometry.kind = "embedded"``; no public checkpoint fits it (one strided convolution patches a
view, where VGGT-Omega runs a DINOv3 ViT). ``"vggt-omega"`` is :mod:`.vggt_omega`, which the public
checkpoint loads into; :func:`build_geometry_encoder` builds the one the recipe names.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import UserError
from ..pixels import to_unit
from ..recipe import GeometryConfig

ROPE_FREQ = 100.0  # VGGT's RoPE-2D base frequency
LAYER_SCALE_INIT = 0.01  # VGGT's block layer-scale init
MLP_RATIO = 4.0
POSE_DIM = 4  # (dx, dy, sin dyaw, cos dyaw)
LOG_DEPTH_INIT = math.log(3.0)  # indoor scenes: start the depth head near 3 m
_RESNET_MEAN = (0.485, 0.456, 0.406)
_RESNET_STD = (0.229, 0.224, 0.225)


@dataclass
class GeometryOutput:
    """What the encoder returns; `depth`, `log_depth` and `pose` are None when heads are skipped."""

    levels: list[torch.Tensor]  # each [B, K, H_s, W_s, 2 * width]
    depth: torch.Tensor | None = None  # [B, K, S, S] metres
    log_depth: torch.Tensor | None = None  # [B, K, S, S]
    pose: torch.Tensor | None = None  # [B, K, 4] relative to view 0


# ---------------------------------------------------------------------------------------------
# transformer pieces


def rope_tables(pos: torch.Tensor, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """cos/sin tables [L, head_dim] for 2-D positions [L, 2] (row, col).

    The first half of each head's channels rotates with the row, the second half with the column;
    within a half, channel pairs (i, i + d/2) rotate at frequency ROPE_FREQ^(-2i/d). This is the
    reference (rotate-half) form, as VGGT writes it; the encoder runs the same rotation as
    :func:`rope_phases`, computed once per forward and shared by every block.
    """
    d = head_dim // 2
    inv = 1.0 / (ROPE_FREQ ** (torch.arange(0, d, 2, device=pos.device, dtype=torch.float32) / d))
    ang = pos.to(torch.float32)[..., None] * inv  # [L, 2, d/2]
    ang = torch.cat([ang, ang], dim=-1).flatten(-2)  # [L, head_dim]: row half, then column half
    return ang.cos(), ang.sin()


def _rotate_halves(x: torch.Tensor) -> torch.Tensor:
    """Rotate-half applied separately to the row half and the column half of the last axis."""
    q = x.unflatten(-1, (2, 2, x.shape[-1] // 4))
    return torch.stack((-q[..., 1, :], q[..., 0, :]), dim=-2).flatten(-3)


def apply_rope_2d(x: torch.Tensor, tables: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """Rotate [N, heads, L, D] queries or keys by the tables of :func:`rope_tables` ([L, D])."""
    cos, sin = (t.to(x.dtype) for t in tables)
    return x * cos + _rotate_halves(x) * sin


def rope_pair_order(head_dim: int) -> torch.Tensor:
    """Channel permutation that puts each RoPE-2D rotation pair (i, i + d/4 within a half) side by side.

    In this order the rotation of :func:`apply_rope_2d` is one complex product per pair
    (:func:`rope_phases`), one pass over the queries instead of five (negate, stack, two products,
    sum). A common permutation of query and key channels leaves every score q.k unchanged, so the
    encoder permutes the q/k rows of its ``qkv`` weight on the fly; the stored weights keep VGGT's layout.
    """
    half, quarter = head_dim // 2, head_dim // 4
    j = torch.arange(quarter)
    pairs = torch.stack([j, j + quarter], dim=-1).flatten()  # 0, q, 1, q+1, ...
    return torch.cat([pairs, pairs + half])


def rope_phases(pos: torch.Tensor, head_dim: int) -> torch.Tensor:
    """Complex rotations [L, head_dim/2] for 2-D positions [L, 2], in :func:`rope_pair_order`."""
    d = head_dim // 2
    inv = 1.0 / (ROPE_FREQ ** (torch.arange(0, d, 2, device=pos.device, dtype=torch.float32) / d))
    ang = (pos.to(torch.float32)[..., None] * inv).flatten(-2)  # [L, 2 * d/2]: row pairs, then column pairs
    return torch.polar(torch.ones_like(ang), ang)


@functools.lru_cache(maxsize=64)
def _qk_order(heads: int, head_dim: int, rope: bool, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """(per-head channel order, q/k rows of the qkv weight in that order) for :meth:`Attention.attend`.

    Cached rather than kept as buffers, so nothing needs restoring in a module materialised from
    the meta device.
    """
    order = rope_pair_order(head_dim) if rope else torch.arange(head_dim)
    rows = (torch.arange(heads)[:, None] * head_dim + order).flatten()
    return order.to(device), torch.cat([rows, rows + heads * head_dim]).to(device)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int, rope: bool = True) -> None:
        super().__init__()
        if dim % heads or (dim // heads) % 4:
            raise UserError(f"geometry width {dim} must split into {heads} heads of a multiple of 4 channels")
        self.heads = heads
        self.qkv = nn.Linear(dim, dim * 3)
        self.q_norm = nn.LayerNorm(dim // heads)
        self.k_norm = nn.LayerNorm(dim // heads)
        self.proj = nn.Linear(dim, dim)
        self.rope = rope

    def attend(self, x: torch.Tensor, phases: torch.Tensor | None = None) -> torch.Tensor:
        """Attention output before `proj`, [N, L, dim]; `phases` from :func:`rope_phases`.

        Computes qkv -> per-head qk-LayerNorm -> RoPE-2D -> SDPA like the reference, with q and k
        in :func:`rope_pair_order` (an exact reordering): they come out of one contiguous matmul,
        are normalised in one LayerNorm call and rotated by one complex product.
        """
        n, length, dim = x.shape
        h, d = self.heads, dim // self.heads
        order, rows = _qk_order(h, d, self.rope, x.device)
        qk = F.linear(x, self.qkv.weight[rows], self.qkv.bias[rows]).view(n, length, 2, h, d)
        v = F.linear(x, self.qkv.weight[2 * dim :], self.qkv.bias[2 * dim :]).view(n, length, h, d)
        if self.q_norm.eps != self.k_norm.eps:
            raise ValueError("q_norm and k_norm must share eps")
        weight = torch.stack([self.q_norm.weight[order], self.k_norm.weight[order]])[:, None]
        bias = torch.stack([self.q_norm.bias[order], self.k_norm.bias[order]])[:, None]
        qk = torch.addcmul(bias, F.layer_norm(qk, (d,), eps=self.q_norm.eps), weight)  # [N, L, 2, h, d]
        if self.rope and phases is not None:
            rotated = torch.view_as_complex(qk.view(n, length, 2, h, d // 2, 2)) * phases.view(length, 1, 1, d // 2)
            qk = torch.view_as_real(rotated).view(n, length, 2, h, d)
        q, k = qk.unbind(2)
        y = F.scaled_dot_product_attention(q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        return y.transpose(1, 2).reshape(n, length, dim)

    def forward(self, x: torch.Tensor, phases: torch.Tensor | None = None) -> torch.Tensor:
        return self.proj(self.attend(x, phases))


class Mlp(nn.Module):
    def __init__(self, dim: int, hidden: int, out: int | None = None) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, out if out is not None else dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))


class LayerScale(nn.Module):
    def __init__(self, dim: int, init: float | None = None) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.full((dim,), LAYER_SCALE_INIT if init is None else init))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block with qk-norm, RoPE-2D and layer scale (VGGT's)."""

    def __init__(self, dim: int, heads: int, rope: bool = True) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, rope=rope)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * MLP_RATIO))
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor, phases: torch.Tensor | None = None) -> torch.Tensor:
        # x + ls(W y + b) as one matmul with the layer scale folded into W and b (gamma * W is a
        # [dim, hidden] product, the activations are not touched twice); the same function.
        g1, g2 = self.ls1.gamma, self.ls2.gamma
        proj, fc2 = self.attn.proj, self.mlp.fc2
        x = F.linear(self.attn.attend(self.norm1(x), phases), proj.weight * g1[:, None], proj.bias * g1).add_(x)
        hidden = F.gelu(self.mlp.fc1(self.norm2(x)))
        return F.linear(hidden, fc2.weight * g2[:, None], fc2.bias * g2).add_(x)


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, dim: int) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


def _first_and_others(token: torch.Tensor, b: int, k: int) -> torch.Tensor:
    """[1, 2, n, C] -> [B*K, n, C]: index 0 for view 0, index 1 for views 1..K-1."""
    first = token[:, :1].expand(b, 1, *token.shape[2:])
    others = token[:, 1:].expand(b, k - 1, *token.shape[2:])
    return torch.cat([first, others], dim=1).reshape(b * k, *token.shape[2:])


def _others(token: torch.Tensor, b: int, k: int) -> torch.Tensor:
    """[1, 2, n, C] -> [B*K, n, C]: index 1 (the non-reference views' token) for every view."""
    return token[:, 1:].expand(b, k, *token.shape[2:]).reshape(b * k, *token.shape[2:])


class Aggregator(nn.Module):
    """Alternating frame/global attention over [camera | registers | patches] tokens of K views."""

    def __init__(self, cfg: GeometryConfig) -> None:
        super().__init__()
        self.patch_size = cfg.patch_size
        self.registers = cfg.registers
        self.patch_start_idx = 1 + cfg.registers
        self.cross_view = cfg.cross_view
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.width)
        self.frame_blocks = nn.ModuleList(Block(cfg.width, cfg.heads) for _ in range(cfg.depth))
        self.global_blocks = nn.ModuleList(Block(cfg.width, cfg.heads) for _ in range(cfg.depth))
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, cfg.width) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, cfg.registers, cfg.width) * 1e-6)

    def positions(self, hs: int, ws: int, device: torch.device) -> torch.Tensor:
        """[1 + R + hs*ws, 2] (row, col) of one view's tokens: special tokens at 0, patches from 1."""
        rows = torch.arange(hs, device=device).repeat_interleave(ws)
        cols = torch.arange(ws, device=device).repeat(hs)
        patch = torch.stack([rows, cols], dim=-1) + 1
        special = torch.zeros(self.patch_start_idx, 2, dtype=patch.dtype, device=device)
        return torch.cat([special, patch], dim=0)

    def forward(self, frames: torch.Tensor, keep: set[int], reference: bool = True) -> dict[int, torch.Tensor]:
        """frames [B, K, 3, S, S] in [-1, 1] -> {pair index: [B, K, P, 2C]} for the pairs in `keep`.

        ``reference=False`` gives every view the "other" camera/register tokens (no view 0): with
        ``cross_view`` off, a non-reference view encoded alone this way is what it is inside a set.
        """
        b, k, _, h, w = frames.shape
        # constants, not buffers: a model built on the meta device then loads every tensor it has
        mean, std = (frames.new_tensor(c).view(1, 1, 3, 1, 1) for c in (_RESNET_MEAN, _RESNET_STD))
        x = ((frames + 1.0) * 0.5 - mean) / std
        patches = self.patch_embed(x.reshape(b * k, 3, h, w))
        hs, ws = h // self.patch_size, w // self.patch_size
        special = ((_first_and_others(self.camera_token, b, k), _first_and_others(self.register_token, b, k))
                   if reference else (_others(self.camera_token, b, k), _others(self.register_token, b, k)))
        tokens = torch.cat([*special, patches], dim=1)
        n, p, c = tokens.shape
        head_dim = c // self.frame_blocks[0].attn.heads if len(self.frame_blocks) else c
        phases_frame = rope_phases(self.positions(hs, ws, frames.device), head_dim)
        phases_global = phases_frame.repeat(k, 1)  # the same per-view positions, K times
        out: dict[int, torch.Tensor] = {}
        for i, (frame_block, global_block) in enumerate(zip(self.frame_blocks, self.global_blocks)):
            tokens = frame_block(tokens.reshape(n, p, c), phases_frame)
            frame_out = tokens.view(b, k, p, c)
            if self.cross_view:
                tokens = global_block(tokens.reshape(b, k * p, c), phases_global)
            else:  # per view: a view's tokens never meet another view's
                tokens = global_block(tokens, phases_frame)
            if i in keep:
                out[i] = torch.cat([frame_out, tokens.view(b, k, p, c)], dim=-1)
        return out


# ---------------------------------------------------------------------------------------------
# heads


class ResidualConvUnit(nn.Module):
    def __init__(self, features: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(features, features, 3, padding=1)
        self.conv2 = nn.Conv2d(features, features, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.conv2(F.relu(self.conv1(F.relu(x)))) + x


class FeatureFusionBlock(nn.Module):
    def __init__(self, features: int, has_residual: bool = True) -> None:
        super().__init__()
        self.resConfUnit1 = ResidualConvUnit(features) if has_residual else None
        self.resConfUnit2 = ResidualConvUnit(features)
        self.out_conv = nn.Conv2d(features, features, 1)

    def forward(self, x: torch.Tensor, skip: torch.Tensor | None, size: tuple[int, int]) -> torch.Tensor:
        if skip is not None and self.resConfUnit1 is not None:
            x = x + self.resConfUnit1(skip)
        x = self.resConfUnit2(x)
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=True)
        return self.out_conv(x)


class Scratch(nn.Module):
    def __init__(self, in_channels: list[int], features: int) -> None:
        super().__init__()
        for i, ch in enumerate(in_channels, start=1):
            setattr(self, f"layer{i}_rn", nn.Conv2d(ch, features, 3, padding=1, bias=False))
        self.refinenet1 = FeatureFusionBlock(features)
        self.refinenet2 = FeatureFusionBlock(features)
        self.refinenet3 = FeatureFusionBlock(features)
        self.refinenet4 = FeatureFusionBlock(features, has_residual=False)
        self.output_conv1 = nn.Conv2d(features, features // 2, 3, padding=1)
        self.output_conv2 = nn.Sequential(
            nn.Conv2d(features // 2, 32, 3, padding=1), nn.ReLU(), nn.Conv2d(32, 1, 1)
        )
        nn.init.constant_(self.output_conv2[2].bias, LOG_DEPTH_INIT)


class DPTHead(nn.Module):
    """DPT depth head over four token levels: grids at 4x, 2x, 1x, 1/2x the patch grid, fused coarse to fine."""

    def __init__(self, dim_in: int, features: int) -> None:
        super().__init__()
        chans = [features, features * 2, features * 4, features * 4]  # VGGT: 256, 512, 1024, 1024
        self.norm = nn.LayerNorm(dim_in)
        self.projects = nn.ModuleList(nn.Conv2d(dim_in, c, 1) for c in chans)
        self.resize_layers = nn.ModuleList([
            nn.ConvTranspose2d(chans[0], chans[0], 4, stride=4),
            nn.ConvTranspose2d(chans[1], chans[1], 2, stride=2),
            nn.Identity(),
            nn.Conv2d(chans[3], chans[3], 3, stride=2, padding=1),
        ])
        self.scratch = Scratch(chans, features)

    def forward(self, levels: list[torch.Tensor], image_size: tuple[int, int]) -> torch.Tensor:
        """levels: 4 x [N, Hs, Ws, dim_in] -> log-depth [N, H, W]."""
        s = self.scratch
        maps = []
        for i, x in enumerate(levels):
            x = self.norm(x).permute(0, 3, 1, 2)
            x = self.resize_layers[i](self.projects[i](x))
            maps.append(getattr(s, f"layer{i + 1}_rn")(x))
        l1, l2, l3, l4 = maps
        path = s.refinenet4(l4, None, l3.shape[-2:])
        path = s.refinenet3(path, l3, l2.shape[-2:])
        path = s.refinenet2(path, l2, l1.shape[-2:])
        path = s.refinenet1(path, l1, (2 * l1.shape[-2], 2 * l1.shape[-1]))
        out = F.interpolate(s.output_conv1(path), size=image_size, mode="bilinear", align_corners=True)
        return s.output_conv2(out)[:, 0]


class CameraHead(nn.Module):
    """Transformer trunk over the K camera tokens -> pose of every view relative to view 0."""

    def __init__(self, dim_in: int, heads: int, trunk: int) -> None:
        super().__init__()
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk = nn.ModuleList(Block(dim_in, heads, rope=False) for _ in range(trunk))
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.pose_branch = Mlp(dim_in, dim_in // 2, POSE_DIM)

    def forward(self, camera_tokens: torch.Tensor) -> torch.Tensor:
        """[B, K, dim_in] -> [B, K, 4]; view 0 is identity (0, 0, 0, 1)."""
        x = self.token_norm(camera_tokens)
        for block in self.trunk:
            x = block(x)
        pose = self.pose_branch(self.trunk_norm(x))
        identity = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=pose.dtype, device=pose.device)
        return torch.cat([identity.expand(pose.shape[0], 1, POSE_DIM), pose[:, 1:]], dim=1)


# ---------------------------------------------------------------------------------------------


def _check_config(cfg: GeometryConfig) -> None:
    if cfg.image_size % cfg.patch_size:
        raise UserError(f"model.geometry.image_size {cfg.image_size} must be a multiple of patch_size {cfg.patch_size}")
    if (cfg.image_size // cfg.patch_size) % 2:
        raise UserError("model.geometry.image_size / patch_size must be even (the depth head halves the grid)")
    if len(cfg.levels) != 4:
        raise UserError(f"model.geometry.levels must name 4 blocks (the DPT depth head reads four), got {list(cfg.levels)}")
    if any(not 0 <= lv < cfg.depth for lv in cfg.levels) or list(cfg.levels) != sorted(set(cfg.levels)):
        raise UserError(f"model.geometry.levels must be increasing block indices in [0, {cfg.depth}), got {list(cfg.levels)}")
    if cfg.head_width < 2 or cfg.camera_trunk < 0 or cfg.registers < 0:
        raise UserError("model.geometry.head_width must be at least 2 and camera_trunk, registers non-negative")


class LevelGridEncoder(nn.Module):
    """What the model reads of either geometry kind: ``len(levels)`` grids of width 2C over the patch grid."""

    def __init__(self, cfg: GeometryConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.levels_idx = tuple(cfg.levels)

    @property
    def level_dim(self) -> int:
        return 2 * self.cfg.width

    @property
    def level_dims(self) -> list[int]:
        return [self.level_dim] * len(self.levels_idx)

    @property
    def grid(self) -> tuple[int, int]:
        """(H_s, W_s) of the patch grid."""
        g = self.cfg.image_size // self.cfg.patch_size
        return g, g


class GeometryEncoder(LevelGridEncoder):
    """frames [B, K, 3, S, S] in [-1, 1] -> selected level grids, plus depth and pose for pretraining."""

    def __init__(self, cfg: GeometryConfig) -> None:
        _check_config(cfg)
        super().__init__(cfg)
        self.aggregator = Aggregator(cfg)
        self.depth_head = DPTHead(2 * cfg.width, cfg.head_width)
        self.camera_head = CameraHead(2 * cfg.width, cfg.heads, cfg.camera_trunk)

    def prepare(self, frames) -> torch.Tensor:
        """History frames -> this encoder's input (:func:`prepare_geometry_input`); each kind resizes its own way."""
        return prepare_geometry_input(frames, self.cfg.image_size)

    def view_levels(self, views: torch.Tensor, reference: bool) -> torch.Tensor:
        """Per-view features of views encoded each on its own: [N, 3, S, S] -> [N, L, H_s, W_s, 2C].

        Only with ``cross_view`` off, where a view's features depend on its own pixels and on
        whether it is the reference view 0 alone, which keeps every view's numbers
        independent of how many are encoded together (each is a batch row of its own), so a
        per-frame cache (``wnm3d encode-frames``) and this path agree.
        """
        if self.cfg.cross_view:
            raise UserError("per-view geometry features need model.geometry.cross_view = false")
        hs, ws = self.grid
        n = views.shape[0]
        if n == 0:
            return views.new_zeros(0, len(self.levels_idx), hs, ws, self.level_dim)
        start = self.aggregator.patch_start_idx
        tokens = self.aggregator(views[:, None], set(self.levels_idx), reference=reference)
        return torch.stack([tokens[i][:, 0, start:].reshape(n, hs, ws, self.level_dim) for i in self.levels_idx], dim=1)

    def forward(self, frames: torch.Tensor, heads: bool = True) -> GeometryOutput:
        s = self.cfg.image_size
        if frames.dim() != 5 or frames.shape[2] != 3 or frames.shape[3] != s or frames.shape[4] != s:
            raise UserError(f"geometry input must be [B, K, 3, {s}, {s}], got {tuple(frames.shape)}")
        b, k = frames.shape[:2]
        last = self.cfg.depth - 1
        tokens = self.aggregator(frames, set(self.levels_idx) | ({last} if heads else set()))
        hs, ws = self.grid
        start = self.aggregator.patch_start_idx
        levels = [tokens[i][:, :, start:].reshape(b, k, hs, ws, self.level_dim) for i in self.levels_idx]
        if not heads:
            return GeometryOutput(levels=levels)
        log_depth = self.depth_head([lv.reshape(b * k, hs, ws, -1) for lv in levels], (s, s)).view(b, k, s, s)
        pose = self.camera_head(tokens[last][:, :, 0])
        return GeometryOutput(levels=levels, depth=log_depth.exp(), log_depth=log_depth, pose=pose)


def build_geometry_encoder(cfg: GeometryConfig) -> nn.Module:
    """The frozen encoder ``model.geometry.kind`` names: the project's own or VGGT-Omega's aggregator."""
    if cfg.kind == "vggt-omega":
        from .vggt_omega import VggtOmegaEncoder  # deferred: vggt_omega builds on this module's pieces

        return VggtOmegaEncoder(cfg)
    return GeometryEncoder(cfg)


def parameter_groups(encoder: nn.Module) -> dict[str, int]:
    """Parameters of the aggregator (what a geometry checkpoint fills), of its parts, and of any heads.

    Works on the meta device; ``aggregator.<part>`` entries split the ``aggregator`` total.
    """
    groups: dict[str, int] = {}
    for name, p in encoder.named_parameters():
        parts = name.split(".")
        groups[parts[0]] = groups.get(parts[0], 0) + p.numel()
        if parts[0] == "aggregator":
            sub = ".".join(parts[:2])
            groups[sub] = groups.get(sub, 0) + p.numel()
    order = ["aggregator"] + sorted(k for k in groups if k.startswith("aggregator.")) + sorted(
        k for k in groups if k.split(".")[0] != "aggregator")
    return {k: groups[k] for k in order}


# ---------------------------------------------------------------------------------------------
# inputs and targets


def channels_first_frames(frames) -> torch.Tensor:
    """The frames a geometry encoder accepts, as a tensor ``[..., 3, H, W]`` of their own dtype.

    uint8 RGB ``[..., H, W, 3]`` (numpy or torch, the simulator's layout) or a float tensor
    ``[..., 3, H, W]`` in [-1, 1] (the backbone's layout); anything else is a one-line UserError.
    Each encoder then maps the values to its own range.
    """
    if isinstance(frames, np.ndarray):
        frames = torch.from_numpy(np.ascontiguousarray(frames))
    if not isinstance(frames, torch.Tensor):
        raise UserError(f"geometry frames must be an array or tensor, got {type(frames).__name__}")
    if frames.dtype == torch.uint8:
        if frames.dim() < 3 or frames.shape[-1] != 3:
            raise UserError(f"uint8 geometry frames must be [..., H, W, 3], got {tuple(frames.shape)}")
        return frames.movedim(-1, -3)
    if frames.is_floating_point():
        if frames.dim() < 3 or frames.shape[-3] != 3:
            raise UserError(f"float geometry frames must be [..., 3, H, W] in [-1, 1], got {tuple(frames.shape)}")
        return frames
    raise UserError(f"geometry frames must be uint8 or float, got {frames.dtype}")


def prepare_geometry_input(frames, size: int) -> torch.Tensor:
    """History frames (:func:`channels_first_frames`) -> the encoder's square input in [-1, 1].

    Frames are resized (not cropped) to `size` x `size` with antialiased bilinear filtering, as the
    paper resizes its 160x320 history to 512x512 for VGGT-Omega.
    """
    x = channels_first_frames(frames)
    x = to_unit(x) if x.dtype == torch.uint8 else x.float()
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:])
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x.clamp(-1.0, 1.0).reshape(*lead, 3, size, size)


def prepare_geometry_depth(depth, size: int) -> torch.Tensor:
    """Depth ``[..., H, W]`` (metres) -> ``[..., size, size]`` by nearest sampling (no mixed edges)."""
    d = torch.as_tensor(np.asarray(depth) if not isinstance(depth, torch.Tensor) else depth).float()
    lead = d.shape[:-2]
    d = d.reshape(-1, 1, *d.shape[-2:])
    if d.shape[-2:] != (size, size):
        d = F.interpolate(d, size=(size, size), mode="nearest-exact")
    return d.reshape(*lead, size, size)


def pose_encoding(rel: torch.Tensor) -> torch.Tensor:
    """(dx, dy, dyaw) -> (dx, dy, sin dyaw, cos dyaw), the camera head's target."""
    return torch.cat([rel[..., :2], rel[..., 2:3].sin(), rel[..., 2:3].cos()], dim=-1)


def pose_decoding(enc: torch.Tensor) -> torch.Tensor:
    """(dx, dy, s, c) -> (dx, dy, atan2(s, c))."""
    return torch.cat([enc[..., :2], torch.atan2(enc[..., 2:3], enc[..., 3:4])], dim=-1)
