"""3D Scene-to-Token Adapter (paper Sec. 3.3, Appendix A.1).

The frozen geometry encoder yields L feature grids on one shared history x height x width source
lattice; the DiT wants a fixed-length prefix of N_c = T_c*H_c*W_c tokens at its own width. The
adapter bridges both mismatches in four stages, each a named child module so a checkpoint reads
like the paper:

1. ``level_proj.{l}`` + ``gate``: per-level LayerNorm + Linear to d_s, then a location-wise softmax
   over levels of a shared scalar gate (eq. multilevel_scene_fusion). The levels share the source
   lattice, so fusion needs no resampling.
2. ``base_proj``, ``slots``, ``struct``: the fused memory is average-pooled onto the target lattice
   (B_t) and the initial queries are Q0 = slots + P_B(B_t) + E_struct
   (eq. scene_query_initialization).
3. ``resamplers.{r}``: anchored deformable resampling. Every query owns a fixed anchor (its target
   cell centre mapped onto the source lattice) and reads only heads x points trilinear samples
   within a bounded box around it, never the whole memory.
4. ``refine.{i}`` + ``detail_head`` + ``coarse_head``: factorised spatial-then-temporal
   self-attention over the lattice, then C = Flatten(H_detail(STRefine(Q^R)) + H_coarse(B_t))
   (eq. scene_to_token_adapter).

Coordinates. Source and target lattices are aligned as volumes: both span the unit cube, cell k of
an axis of size n has centre (k + 0.5) / n. This is exactly the convention of
``grid_sample(align_corners=False)`` (normalised coordinate 2c - 1) and of adaptive pooling, so a
query's anchor sits at the centre of the source region that was pooled into its base.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import UserError
from ..recipe import AdapterConfig

__all__ = [
    "SceneToTokenAdapter",
    "DeformableSampler",
    "ResampleLayer",
    "SpatioTemporalBlock",
    "StructuredEmbedding",
    "fourier_features",
    "fourier_dim",
    "cell_centres",
]


def fourier_dim(bands: int, axes: int = 3) -> int:
    """Width of :func:`fourier_features`: the raw coordinate plus a sin/cos pair per band, per axis."""
    return axes * (2 * bands + 1)


def fourier_features(coords: Tensor, bands: int) -> Tensor:
    """NeRF-style code of unit-cube coordinates: [c, sin(2^k pi c), cos(2^k pi c)] for k < bands.

    The raw coordinate is kept so the code stays injective and smooth even where a high band
    aliases on a coarse lattice.
    """
    freqs = math.pi * (2.0 ** torch.arange(bands, device=coords.device, dtype=coords.dtype))
    angles = coords.unsqueeze(-1) * freqs  # [..., axes, bands]
    code = torch.cat([coords.unsqueeze(-1), angles.sin(), angles.cos()], dim=-1)
    return code.flatten(-2)


def cell_centres(shape: Sequence[int]) -> Tensor:
    """Unit-cube (t, y, x) centres of every cell of a lattice, row-major: [prod(shape), 3]."""
    axes = [(torch.arange(n, dtype=torch.float32) + 0.5) / n for n in shape]
    grid = torch.meshgrid(*axes, indexing="ij")
    return torch.stack(grid, dim=-1).reshape(-1, len(shape))


class StructuredEmbedding(nn.Module):
    """E_struct: global + temporal[t] + row[y] + column[x] + Linear(Fourier(t, y, x)) + type.

    The learned per-axis tables give each lattice index a free code; the Fourier term adds a
    smooth code of where the cell sits in the unit cube, which is what relates a target cell to
    its source region. The query-type embedding labels a query's kind: every query here is a
    scene token (type 0), so it acts as the scene-token marker in the DiT's shared token space;
    ``query_types > 1`` with ``type_ids`` lets other query kinds share the module.
    """

    def __init__(self, lattice: Sequence[int], width: int, bands: int, query_types: int = 1,
                 type_ids: Tensor | None = None):
        super().__init__()
        t, h, w = lattice
        self.lattice = tuple(lattice)
        self.bands = bands
        self.global_embed = nn.Parameter(torch.zeros(width))
        self.temporal = nn.Parameter(torch.zeros(t, width))
        self.row = nn.Parameter(torch.zeros(h, width))
        self.column = nn.Parameter(torch.zeros(w, width))
        self.coord = nn.Linear(fourier_dim(bands), width)
        self.query_type = nn.Embedding(query_types, width)
        if type_ids is None:
            type_ids = torch.zeros(t * h * w, dtype=torch.long)
        self.register_buffer("type_ids", type_ids.to(torch.long))
        for table in (self.global_embed, self.temporal, self.row, self.column):
            nn.init.normal_(table, std=0.02)
        nn.init.normal_(self.query_type.weight, std=0.02)

    def forward(self) -> Tensor:
        t, h, w = self.lattice
        width = self.global_embed.shape[0]
        grid = (
            self.temporal.view(t, 1, 1, width)
            + self.row.view(1, h, 1, width)
            + self.column.view(1, 1, w, width)
        ).reshape(t * h * w, width)
        centres = cell_centres(self.lattice).to(device=self.coord.weight.device, dtype=self.coord.weight.dtype)
        coord = self.coord(fourier_features(centres, self.bands))
        return self.global_embed + grid + coord + self.query_type(self.type_ids)


class HeadwiseLinear(nn.Module):
    """A separate Linear per head, so each head embeds its own sampled coordinates."""

    def __init__(self, heads: int, in_dim: int, out_dim: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(heads, in_dim, out_dim))
        self.bias = nn.Parameter(torch.zeros(heads, out_dim))
        nn.init.normal_(self.weight, std=in_dim ** -0.5)

    def forward(self, x: Tensor) -> Tensor:  # x [..., heads, P, in] -> [..., heads, P, out]
        return torch.einsum("...hpi,hio->...hpo", x, self.weight) + self.bias.unsqueeze(-2)


def _direction_bias(heads: int, points: int) -> Tensor:
    """Initial offsets: head h looks along its own 3-D direction, point p at (p+1)/(P+1) of the reach.

    Directions are a Fibonacci sphere so heads start spread around the anchor instead of
    collapsing onto it (Deformable-DETR's trick, in 3-D). Returned pre-tanh.
    """
    k = torch.arange(heads, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * k / heads
    r = torch.sqrt((1.0 - z * z).clamp_min(0.0))
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    dirs = torch.stack([z, r * torch.sin(phi), r * torch.cos(phi)], dim=-1)  # (t, y, x)
    scale = (torch.arange(points, dtype=torch.float64) + 1.0) / (points + 1.0)
    frac = dirs[:, None, :] * scale[None, :, None]  # [H, P, 3], |frac| < 1
    return torch.atanh(frac.clamp(-0.999, 0.999)).to(torch.float32)


class DeformableSampler(nn.Module):
    """Anchored deformable resampling of the source memory (no attention over the full memory).

    For query n with anchor a_n (source cells), head h and point p:
      loc = a_n + radius * tanh(offsets(q_n))_{h,p}      (source cells, per axis)
      s   = trilinear(value_h, loc) + coord_embed_h(Fourier((loc + 0.5) / size))
      out = out_proj(concat_h sum_p softmax_p(weights(q_n))_{h,p} * s)
    The tanh bound makes the read set of every query a known box: anchor +- radius cells, plus
    one cell for the interpolation footprint. Samples outside the source volume read zeros
    (``padding_mode="zeros"``, as in Deformable DETR); their coordinate embedding still says
    where they fell, so the weights can learn to discount them, whereas border padding would
    silently duplicate edge features under an out-of-range coordinate code.
    """

    def __init__(self, width: int, heads: int, points: int, source_shape: Sequence[int],
                 lattice: Sequence[int], offset_radius: Sequence[float], bands: int):
        super().__init__()
        self.heads, self.points, self.bands = heads, points, bands
        self.head_dim = width // heads
        self.value_proj = nn.Linear(width, width)
        self.offsets = nn.Linear(width, heads * points * 3)
        self.weights = nn.Linear(width, heads * points)
        self.coord_embed = HeadwiseLinear(heads, fourier_dim(bands), self.head_dim)
        self.out_proj = nn.Linear(width, width)
        # Geometry constants are rebuilt on the fly (tiny) rather than kept as buffers, so a model
        # built on the meta device and materialised with to_empty() needs nothing restored.
        self.source_shape = tuple(int(v) for v in source_shape)
        self.lattice = tuple(int(v) for v in lattice)
        self.offset_radius = tuple(float(r) for r in offset_radius)
        # Small query dependence from step 0 (raw std ~0.1 for a unit-variance query), so the
        # offsets and the query norm before them are trained from the first update.
        nn.init.normal_(self.offsets.weight, std=0.1 / math.sqrt(width))
        with torch.no_grad():
            self.offsets.bias.copy_(_direction_bias(heads, points).reshape(-1))
        nn.init.zeros_(self.weights.weight)
        nn.init.zeros_(self.weights.bias)

    def _constant(self, values, device) -> Tensor:
        return torch.tensor(values, dtype=torch.float32, device=device)

    def anchor_cells(self, device=None) -> Tensor:
        """Anchors [N, 3] in source-cell index units: unit-cube centre c -> c * n - 0.5."""
        size = self._constant(self.source_shape, device)
        return cell_centres(self.lattice).to(size.device) * size - 0.5

    def locations(self, queries: Tensor) -> Tensor:
        """Sampling locations [B, N, heads, points, 3] in source-cell index units (t, y, x)."""
        b, n, _ = queries.shape
        raw = self.offsets(queries).view(b, n, self.heads, self.points, 3)
        anchors = self.anchor_cells(queries.device)
        radius = self._constant(self.offset_radius, queries.device)
        return anchors[None, :, None, None, :] + radius * torch.tanh(raw)

    def forward(self, queries: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        b, n, width = queries.shape
        k, hs, ws = memory.shape[1:4]
        heads, points, hd = self.heads, self.points, self.head_dim
        value = self.value_proj(memory).view(b, k, hs, ws, heads, hd)
        value = value.permute(0, 4, 5, 1, 2, 3).reshape(b * heads, hd, k, hs, ws)
        loc = self.locations(queries)
        unit = (loc + 0.5) / self._constant(self.source_shape, loc.device)  # unit-cube coordinates
        grid = (2.0 * unit - 1.0).flip(-1)  # grid_sample wants (x, y, z) = (W, H, D)
        grid = grid.permute(0, 2, 1, 3, 4).reshape(b * heads, n, points, 1, 3)
        sampled = F.grid_sample(value, grid.to(value.dtype), mode="bilinear",
                                padding_mode="zeros", align_corners=False)
        sampled = sampled.view(b, heads, hd, n, points).permute(0, 3, 1, 4, 2)  # [B,N,H,P,hd]
        code = fourier_features(unit.to(queries.dtype), self.bands)
        sampled = sampled + self.coord_embed(code)
        weights = self.weights(queries).view(b, n, heads, points).softmax(dim=-1)
        out = (weights.unsqueeze(-1) * sampled).sum(dim=-2).reshape(b, n, width)
        return self.out_proj(out), loc


def _mlp(width: int, ratio: int = 4) -> nn.Sequential:
    return nn.Sequential(nn.Linear(width, ratio * width), nn.GELU(), nn.Linear(ratio * width, width))


class ResampleLayer(nn.Module):
    """Pre-norm residual wrapper: q += sampler(LN q, memory); q += FFN(LN q)."""

    def __init__(self, width: int, heads: int, points: int, source_shape: Sequence[int],
                 lattice: Sequence[int], offset_radius: Sequence[float], bands: int):
        super().__init__()
        self.norm_q = nn.LayerNorm(width)
        self.sampler = DeformableSampler(width, heads, points, source_shape, lattice, offset_radius, bands)
        self.norm_ffn = nn.LayerNorm(width)
        self.ffn = _mlp(width)

    def forward(self, queries: Tensor, memory: Tensor) -> tuple[Tensor, Tensor]:
        update, loc = self.sampler(self.norm_q(queries), memory)
        queries = queries + update
        return queries + self.ffn(self.norm_ffn(queries)), loc


class SelfAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:  # [B', S, d]
        b, s, d = x.shape
        q, k, v = self.qkv(x).view(b, s, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(q, k, v)
        return self.proj(out.transpose(1, 2).reshape(b, s, d))


class SpatioTemporalBlock(nn.Module):
    """Factorised refinement: spatial attention per temporal slice, temporal attention per location, MLP.

    Factorising keeps the cost at T*(HW)^2 + HW*T^2 instead of (THW)^2 and mirrors the lattice's
    meaning: rows/columns of one history slice, then one location across history.
    """

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.spatial_norm = nn.LayerNorm(width)
        self.spatial_attn = SelfAttention(width, heads)
        self.temporal_norm = nn.LayerNorm(width)
        self.temporal_attn = SelfAttention(width, heads)
        self.mlp_norm = nn.LayerNorm(width)
        self.mlp = _mlp(width)

    def forward(self, x: Tensor) -> Tensor:  # [B, T, H, W, d]
        b, t, h, w, d = x.shape
        s = x.reshape(b * t, h * w, d)
        s = s + self.spatial_attn(self.spatial_norm(s))
        m = s.view(b, t, h * w, d).transpose(1, 2).reshape(b * h * w, t, d)
        m = m + self.temporal_attn(self.temporal_norm(m))
        x = m.view(b, h * w, t, d).transpose(1, 2).reshape(b, t, h, w, d)
        return x + self.mlp(self.mlp_norm(x))


_PIPELINE_ORDER = ("level_proj", "gate", "memory_norm", "slots", "base_proj", "struct",
                   "resamplers", "refine", "detail_head", "coarse_head")


class SceneToTokenAdapter(nn.Module):
    """Geometry features [B, K, Hs, Ws, d_l] x L  ->  scene prefix [B, T_c*H_c*W_c, out_dim].

    ``offset_radius`` (source cells, scalar or per axis (t, y, x)) bounds each sampling point's
    distance from its anchor; the default is one target cell's extent on the source lattice
    (source / target size, at least one cell), so a query reaches its own pooled region and half
    of each neighbour's.

    The detail head's output Linear is zero-initialised: at step 0 the prefix is exactly the
    coarse projection of the pooled scene base, a content-faithful and smooth condition, and the
    randomly initialised resampling/refinement stack enters as a learned correction (the residual
    reading of eq. scene_to_token_adapter, like a zero-initialised control branch). The head's
    weight receives a gradient from the first step (its input is non-zero), so the detail path
    opens after one update.
    """

    def __init__(self, cfg: AdapterConfig, level_dims: Sequence[int], source_shape: Sequence[int],
                 out_dim: int, offset_radius: float | Sequence[float] | None = None):
        super().__init__()
        level_dims = list(level_dims)
        source_shape = tuple(int(s) for s in source_shape)
        lattice = tuple(int(s) for s in cfg.lattice)
        if not level_dims or any(d <= 0 for d in level_dims):
            raise UserError(f"adapter needs at least one positive level width, got {level_dims}")
        if len(source_shape) != 3 or any(s <= 0 for s in source_shape):
            raise UserError(f"adapter source shape must be three positive sizes (K, Hs, Ws), got {source_shape}")
        if len(lattice) != 3 or any(s <= 0 for s in lattice):
            raise UserError(f"model.adapter.lattice must be three positive sizes, got {list(lattice)}")
        if cfg.width <= 0 or cfg.heads <= 0 or cfg.width % cfg.heads != 0:
            raise UserError(f"model.adapter.width ({cfg.width}) must be a positive multiple of heads ({cfg.heads})")
        if cfg.points <= 0 or cfg.resample_layers < 0 or cfg.refine_blocks < 0 or cfg.fourier_bands < 0:
            raise UserError("model.adapter points must be positive and layer/block/band counts non-negative")
        if out_dim <= 0:
            raise UserError(f"adapter output width must be positive, got {out_dim}")
        if offset_radius is None:
            radius = tuple(max(1.0, s / t) for s, t in zip(source_shape, lattice))
        elif isinstance(offset_radius, (int, float)):
            radius = (float(offset_radius),) * 3
        else:
            radius = tuple(float(r) for r in offset_radius)
        if len(radius) != 3 or any(r < 0 for r in radius):
            raise UserError(f"adapter offset radius must be non-negative (t, y, x), got {radius}")

        d = cfg.width
        self.cfg = cfg
        self.level_dims = level_dims
        self.source_shape = source_shape
        self.lattice = lattice
        self.out_dim = out_dim
        self.offset_radius = radius
        self.num_tokens = math.prod(lattice)

        self.level_proj = nn.ModuleList(nn.Sequential(nn.LayerNorm(dl), nn.Linear(dl, d)) for dl in level_dims)
        self.gate = nn.Sequential(nn.Linear(d, max(d // 4, 1)), nn.GELU(), nn.Linear(max(d // 4, 1), 1))
        self.memory_norm = nn.LayerNorm(d)
        self.slots = nn.Parameter(torch.empty(self.num_tokens, d))
        nn.init.normal_(self.slots, std=0.02)
        self.base_proj = nn.Linear(d, d)
        self.struct = StructuredEmbedding(lattice, d, cfg.fourier_bands)
        self.resamplers = nn.ModuleList(
            ResampleLayer(d, cfg.heads, cfg.points, source_shape, lattice, radius, cfg.fourier_bands)
            for _ in range(cfg.resample_layers)
        )
        self.refine = nn.ModuleList(SpatioTemporalBlock(d, cfg.heads) for _ in range(cfg.refine_blocks))
        self.detail_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, out_dim))
        self.coarse_head = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, out_dim))
        nn.init.zeros_(self.detail_head[1].weight)
        nn.init.zeros_(self.detail_head[1].bias)

    def parameter_groups(self) -> "OrderedDict[str, int]":
        """Parameter count per top-level part, in pipeline order (works on the meta device)."""
        counts: dict[str, int] = {}
        for name, p in self.named_parameters():
            top = name.split(".", 1)[0]
            counts[top] = counts.get(top, 0) + p.numel()
        order = [n for n in _PIPELINE_ORDER if n in counts] + [n for n in counts if n not in _PIPELINE_ORDER]
        return OrderedDict((n, counts[n]) for n in order)

    def fuse(self, levels: Sequence[Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        """Eq. multilevel_scene_fusion: alpha^(l)_i = softmax_l g(P^(l)_i), F_bar_i = sum_l alpha^(l)_i P^(l)_i.

        One gate g is shared by all levels (as in the equation) so the weights compare the
        levels' projected content on one scale; the softmax runs at each source location
        separately, which keeps every history-frame patch's correspondence across levels.
        Returns (fused [B,K,Hs,Ws,d_s], alpha [B,K,Hs,Ws,L], projected [B,K,Hs,Ws,L,d_s]).
        """
        projected = torch.stack([proj(f) for proj, f in zip(self.level_proj, levels)], dim=-2)
        alpha = self.gate(projected).squeeze(-1).softmax(dim=-1)
        fused = (alpha.unsqueeze(-1) * projected).sum(dim=-2)
        return fused, alpha, projected

    def _check(self, levels: Sequence[Tensor]) -> None:
        if len(levels) != len(self.level_dims):
            raise ValueError(f"adapter expects {len(self.level_dims)} levels, got {len(levels)}")
        for i, (f, d) in enumerate(zip(levels, self.level_dims)):
            if f.dim() != 5 or tuple(f.shape[1:4]) != self.source_shape or f.shape[-1] != d:
                raise ValueError(
                    f"adapter level {i} must be [B, {', '.join(map(str, self.source_shape))}, {d}], "
                    f"got {list(f.shape)}"
                )

    def forward(self, levels: Sequence[Tensor], return_aux: bool = False):
        """Scene prefix [B, N_c, out_dim]; with ``return_aux`` also a dict of the intermediates:
        ``projected`` [B,K,Hs,Ws,L,d_s], ``alpha`` [B,K,Hs,Ws,L], ``fused`` [B,K,Hs,Ws,d_s],
        ``base`` [B,T_c,H_c,W_c,d_s], ``queries0`` [B,N_c,d_s], ``locations`` (one
        [B,N_c,heads,points,3] per resampling layer, source-cell units (t, y, x)), ``refined``.
        """
        self._check(levels)
        b = levels[0].shape[0]
        t, h, w = self.lattice
        d = self.cfg.width
        fused, alpha, projected = self.fuse(levels)
        base = F.adaptive_avg_pool3d(fused.permute(0, 4, 1, 2, 3), self.lattice).permute(0, 2, 3, 4, 1)
        base_tokens = base.reshape(b, self.num_tokens, d)
        queries = self.slots + self.base_proj(base_tokens) + self.struct()
        queries0 = queries
        memory = self.memory_norm(fused)
        locations = []
        for layer in self.resamplers:
            queries, loc = layer(queries, memory)
            locations.append(loc)
        x = queries.view(b, t, h, w, d)
        for block in self.refine:
            x = block(x)
        tokens = (self.detail_head(x) + self.coarse_head(base)).reshape(b, self.num_tokens, self.out_dim)
        if not return_aux:
            return tokens
        aux = {"projected": projected, "alpha": alpha, "fused": fused, "base": base,
               "queries0": queries0, "locations": locations, "refined": x}
        return tokens, aux
