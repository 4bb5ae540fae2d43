"""3D Scene-to-Token Adapter and the WNM-2D RGB-history prefix."""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch
import torch.nn.functional as F

from wnm3d_cli.errors import UserError
from wnm3d_cli.models.adapter import (
    DeformableSampler,
    SceneToTokenAdapter,
    cell_centres,
    fourier_features,
)
from wnm3d_cli.models.prefix2d import RgbHistoryPrefix
from wnm3d_cli.recipe import AdapterConfig, load_recipe

PAPER_ADAPTER_PARAMS = 23.97e6


def _geometry_dims(recipe):
    m = recipe.model
    side = m.geometry.image_size // m.geometry.patch_size
    return [2 * m.geometry.width] * len(m.geometry.levels), (m.history, side, side)


def _build(recipe_name="smoke", seed=0, **kw):
    recipe = load_recipe(recipe_name)
    dims, source = _geometry_dims(recipe)
    torch.manual_seed(seed)
    adapter = SceneToTokenAdapter(recipe.model.adapter, dims, source, recipe.model.dit.dim, **kw)
    return adapter, dims, source


def _levels(dims, source, batch=2, seed=1):
    g = torch.Generator().manual_seed(seed)
    return [torch.randn(batch, *source, d, generator=g) for d in dims]


def _randomise(module, std=0.5, seed=3):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.copy_(torch.randn(p.shape, generator=g) * std)


# --- shapes -----------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["smoke", "cpu"])
def test_output_shape_matches_lattice(name):
    adapter, dims, source = _build(name)
    recipe = load_recipe(name)
    out, aux = adapter(_levels(dims, source, batch=1), return_aux=True)
    t, h, w = recipe.model.adapter.lattice
    assert out.shape == (1, t * h * w, recipe.model.dit.dim)
    assert aux["base"].shape == (1, t, h, w, recipe.model.adapter.width)
    a = recipe.model.adapter
    assert len(aux["locations"]) == a.resample_layers
    assert aux["locations"][0].shape == (1, t * h * w, a.heads, a.points, 3)
    assert torch.isfinite(out).all()


def test_paper_shapes_on_meta_device():
    with torch.device("meta"):
        adapter = SceneToTokenAdapter(AdapterConfig(), [2048] * 4, (33, 32, 32), 3072)
        out = adapter([torch.empty(1, 33, 32, 32, 2048) for _ in range(4)])
    assert out.shape == (1, 450, 3072)


# --- fusion (eq. multilevel_scene_fusion) -----------------------------------------------------

def test_fusion_weights_and_hand_weighted_sum():
    adapter, dims, source = _build()
    _randomise(adapter.gate, std=0.3)  # a non-trivial gate so the levels get unequal weights
    levels = _levels(dims, source)
    _, aux = adapter(levels, return_aux=True)
    alpha = aux["alpha"]
    assert torch.allclose(alpha.sum(-1), torch.ones_like(alpha[..., 0]), atol=1e-6)
    assert alpha.std() > 1e-3  # the weights really vary across levels/locations

    # Recompute every step by hand from the raw parameters.
    projected = []
    for proj, f in zip(adapter.level_proj, levels):
        ln, lin = proj[0], proj[1]
        x = F.layer_norm(f, (f.shape[-1],), ln.weight, ln.bias, ln.eps)
        projected.append(x @ lin.weight.T + lin.bias)
    g0, g2 = adapter.gate[0], adapter.gate[2]
    logits = torch.stack([F.gelu(p @ g0.weight.T + g0.bias) @ g2.weight.T + g2.bias for p in projected], -1)
    logits = logits.squeeze(-2)
    weights = torch.exp(logits) / torch.exp(logits).sum(-1, keepdim=True)
    fused = sum(weights[..., l : l + 1] * projected[l] for l in range(len(projected)))
    assert torch.allclose(aux["alpha"], weights, atol=1e-6)
    assert torch.allclose(aux["fused"], fused, atol=1e-5)


def test_identical_levels_fuse_to_that_levels_projection():
    adapter, dims, source = _build()
    _randomise(adapter.gate, std=0.3)
    with torch.no_grad():
        for proj in adapter.level_proj[1:]:
            proj.load_state_dict(adapter.level_proj[0].state_dict())
    level = _levels(dims[:1], source)[0]
    _, aux = adapter([level] * len(dims), return_aux=True)
    assert torch.allclose(aux["alpha"], torch.full_like(aux["alpha"], 1 / len(dims)), atol=1e-6)
    assert torch.allclose(aux["fused"], adapter.level_proj[0](level), atol=1e-5)


# --- pooling ----------------------------------------------------------------------------------

def test_pool_matches_hand_adaptive_average():
    cfg = AdapterConfig(width=8, lattice=(2, 2, 3), resample_layers=1, heads=2, points=2,
                        refine_blocks=1, fourier_bands=2)
    source = (3, 5, 4)
    torch.manual_seed(0)
    adapter = SceneToTokenAdapter(cfg, [6, 6], source, 10)
    _, aux = adapter(_levels([6, 6], source, batch=1), return_aux=True)
    fused, base = aux["fused"][0], aux["base"][0]

    def bounds(i, n, o):  # PyTorch's adaptive pooling regions: [floor(i n / o), ceil((i + 1) n / o))
        return (i * n) // o, -(-((i + 1) * n) // o)

    for t in range(2):
        for y in range(2):
            for x in range(3):
                (t0, t1), (y0, y1), (x0, x1) = (bounds(t, 3, 2), bounds(y, 5, 2), bounds(x, 4, 3))
                region = fused[t0:t1, y0:y1, x0:x1].reshape(-1, 8)
                assert torch.allclose(base[t, y, x], region.mean(0), atol=1e-6)
    # Overlapping regions are real here (3 -> 2 frames share frame 1): a strided pool would differ.
    assert bounds(0, 3, 2) == (0, 2) and bounds(1, 3, 2) == (1, 3)


# --- structured queries -----------------------------------------------------------------------

def test_initial_queries_are_slots_plus_base_plus_struct():
    adapter, dims, source = _build()
    _, aux = adapter(_levels(dims, source), return_aux=True)
    b = aux["base"].shape[0]
    base = aux["base"].reshape(b, -1, adapter.cfg.width)
    expected = adapter.slots + adapter.base_proj(base) + adapter.struct()
    assert torch.allclose(aux["queries0"], expected, atol=1e-6)
    # The structured embedding separates every lattice cell (no two queries share a code).
    codes = adapter.struct()
    assert torch.cdist(codes, codes).add(torch.eye(len(codes)) * 1e3).min() > 1e-3


def test_fourier_features_hand_values():
    code = fourier_features(torch.tensor([[0.25, 0.5, 1.0]]), bands=2)
    t = torch.tensor
    expected = torch.cat([
        t([0.25, math.sin(math.pi / 4), math.sin(math.pi / 2), math.cos(math.pi / 4), math.cos(math.pi / 2)]),
        t([0.5, 1.0, 0.0, 0.0, -1.0]),
        t([1.0, 0.0, 0.0, -1.0, 1.0]),
    ])
    assert torch.allclose(code[0], expected, atol=1e-6)


# --- deformable sampler -----------------------------------------------------------------------

def _identity_sampler(source, lattice, width=4, heads=1, points=1):
    s = DeformableSampler(width, heads, points, source, lattice, (1.0, 1.0, 1.0), bands=2)
    with torch.no_grad():
        for lin in (s.value_proj, s.out_proj):
            lin.weight.copy_(torch.eye(width))
            lin.bias.zero_()
        s.offsets.weight.zero_()
        s.offsets.bias.zero_()
        s.coord_embed.weight.zero_()
        s.coord_embed.bias.zero_()
    return s


def test_zero_offset_single_point_reads_the_anchor_cell():
    # Source 3x6x6, lattice 1x2x2: anchors land on source cells (1, 1, 1), (1, 1, 4), (1, 4, 1), (1, 4, 4).
    s = _identity_sampler((3, 6, 6), (1, 2, 2))
    memory = torch.randn(2, 3, 6, 6, 4)
    out, loc = s(torch.randn(2, 4, 4), memory)
    cells = [(1, 1, 1), (1, 1, 4), (1, 4, 1), (1, 4, 4)]
    assert torch.allclose(loc[0, :, 0, 0], torch.tensor(cells, dtype=torch.float32), atol=1e-6)
    for n, (t, y, x) in enumerate(cells):
        assert torch.allclose(out[:, n], memory[:, t, y, x], atol=1e-5)


def test_anchor_between_cells_is_trilinear_mean():
    s = _identity_sampler((2, 2, 2), (1, 1, 1))
    memory = torch.randn(1, 2, 2, 2, 4)
    out, loc = s(torch.randn(1, 1, 4), memory)
    assert torch.allclose(loc[0, 0, 0, 0], torch.tensor([0.5, 0.5, 0.5]))
    assert torch.allclose(out[0, 0], memory[0].reshape(-1, 4).mean(0), atol=1e-5)


def _strong_sampler(source, lattice, radius, seed=0):
    """A sampler with large random offsets (saturating the tanh bound) and random weights."""
    torch.manual_seed(seed)
    s = DeformableSampler(8, 2, 4, source, lattice, radius, bands=2)
    with torch.no_grad():
        s.offsets.weight.normal_(0, 3.0)
        s.offsets.bias.normal_(0, 3.0)
        s.weights.weight.normal_(0, 1.0)
    return s


def test_sampling_locations_stay_within_the_radius_box():
    s = _strong_sampler((5, 16, 16), (2, 3, 3), (1.0, 2.0, 3.0))
    loc = s.locations(torch.randn(3, 18, 8))
    dev = (loc - s.anchor_cells()[None, :, None, None, :]).abs().amax(dim=(0, 2, 3))  # per query, per axis
    assert (dev <= torch.tensor([1.0, 2.0, 3.0]) + 1e-6).all()
    assert (dev > torch.tensor([1.0, 2.0, 3.0]) * 0.5).all()  # the offsets really move


def test_sampler_is_local():
    # Source 4x16x16, lattice 1x2x2, radius 1 cell: anchors at rows/cols 3.5 and 11.5. With the
    # trilinear footprint, query (y, x) reads only rows/cols within anchor +- 2, i.e. cells 1..5 or
    # 10..13; rows/cols 6..9 and 0, 14, 15 are outside every query's support.
    s = _strong_sampler((4, 16, 16), (1, 2, 2), (1.0, 1.0, 1.0))
    queries = torch.randn(1, 4, 8)
    memory = torch.randn(1, 4, 16, 16, 8)
    base, loc = s(queries, memory)
    assert (loc[..., 1:] - s.anchor_cells()[None, :, None, None, 1:]).abs().max() > 0.5

    far = memory.clone()
    far[:, :, 6:10, :] += 100.0  # a band of rows between the anchors
    far[:, :, :, 6:10] += 100.0
    far[:, :, 0] -= 50.0
    far[:, :, 14:] += 70.0
    assert torch.allclose(s(queries, far)[0], base, atol=1e-5)

    near = memory.clone()
    near[:, :, 2:6, 2:6] += 10.0  # around query 0's anchor (row 3.5, col 3.5) only
    out = s(queries, near)[0]
    assert (out[0, 0] - base[0, 0]).abs().max() > 1e-2
    assert torch.allclose(out[0, 1:], base[0, 1:], atol=1e-5)  # the other three queries do not see it


def test_default_radius_is_one_target_cell():
    adapter, _, _ = _build("cpu")  # source 9x8x8 (K = 9 views of 8x8 patches), lattice 3x2x4
    assert adapter.offset_radius == pytest.approx((9 / 3, 8 / 2, 8 / 4))
    assert SceneToTokenAdapter(AdapterConfig(lattice=(9, 5, 10)), [4], (9, 3, 20), 4).offset_radius == (1.0, 1.0, 2.0)


# --- refinement and heads ---------------------------------------------------------------------

def test_detail_head_starts_at_zero_so_output_is_coarse_projection():
    adapter, dims, source = _build()
    out, aux = adapter(_levels(dims, source), return_aux=True)
    b = out.shape[0]
    assert torch.allclose(out, adapter.coarse_head(aux["base"]).reshape(b, -1, adapter.out_dim), atol=1e-6)


def test_refinement_attends_within_slices_then_within_locations():
    adapter, _, _ = _build()
    t, h, w = adapter.lattice
    x = torch.randn(1, t, h, w, adapter.cfg.width)
    x2 = x.clone()
    x2[0, 0, 0, 0] += 3.0 * torch.randn(adapter.cfg.width)  # not a constant shift (LayerNorm erases those)

    def changed(block):
        with torch.no_grad():
            return (block(x2) - block(x)).abs().amax(-1)[0] > 1e-5  # [T, H, W]

    block = adapter.refine[0]
    full = changed(block)
    assert full.all()  # spatial then temporal: one block reaches every cell
    with torch.no_grad():
        saved = block.temporal_attn.proj.weight.clone(), block.temporal_attn.proj.bias.clone()
        block.temporal_attn.proj.weight.zero_()
        block.temporal_attn.proj.bias.zero_()
    spatial_only = changed(block)
    assert spatial_only[0].all() and not spatial_only[1:].any()  # stays in its temporal slice
    with torch.no_grad():
        block.temporal_attn.proj.weight.copy_(saved[0])
        block.temporal_attn.proj.bias.copy_(saved[1])
        block.spatial_attn.proj.weight.zero_()
        block.spatial_attn.proj.bias.zero_()
    temporal_only = changed(block)
    assert temporal_only[:, 0, 0].all() and temporal_only.sum() == t  # stays at its location


def test_gradients_reach_every_parameter():
    adapter, dims, source = _build()
    levels = _levels(dims, source)
    adapter(levels).pow(2).mean().backward()
    # At init only the (zero) detail head's weight and the coarse path are live...
    assert adapter.detail_head[1].weight.grad.abs().sum() > 0
    assert adapter.resamplers[0].sampler.offsets.weight.grad.abs().sum() == 0
    assert adapter.coarse_head[1].weight.grad.abs().sum() > 0
    adapter.zero_grad()
    # ...once the detail head is non-zero, every parameter receives a gradient.
    with torch.no_grad():
        adapter.detail_head[1].weight.normal_(0, 0.05)
    adapter(levels).pow(2).mean().backward()
    dead = [n for n, p in adapter.named_parameters() if p.grad is None or p.grad.abs().sum() == 0]
    assert dead == []
    assert set(adapter.parameter_groups()) == {
        "level_proj", "gate", "memory_norm", "slots", "base_proj", "struct",
        "resamplers", "refine", "detail_head", "coarse_head",
    }


def test_paper_dims_parameter_count():
    with torch.device("meta"):
        adapter = SceneToTokenAdapter(AdapterConfig(), [2048] * 4, (33, 32, 32), 3072)
    groups = adapter.parameter_groups()
    total = sum(groups.values())
    print("\nadapter parameters at paper dims:", {k: f"{v / 1e6:.3f}M" for k, v in groups.items()},
          f"total {total / 1e6:.2f}M (paper 23.97M)")
    assert total == sum(p.numel() for p in adapter.parameters())
    assert abs(total - PAPER_ADAPTER_PARAMS) / PAPER_ADAPTER_PARAMS < 0.20


def test_parameter_names_read_like_the_paper():
    adapter, _, _ = _build()
    names = set(dict(adapter.named_parameters()))
    for expected in ("level_proj.0.1.weight", "gate.0.weight", "slots", "base_proj.weight",
                     "struct.temporal", "struct.row", "struct.column", "struct.coord.weight",
                     "struct.global_embed", "struct.query_type.weight",
                     "resamplers.0.sampler.offsets.weight", "resamplers.0.sampler.coord_embed.weight",
                     "refine.0.spatial_attn.qkv.weight", "refine.0.temporal_attn.qkv.weight",
                     "detail_head.1.weight", "coarse_head.1.weight"):
        assert expected in names


# --- errors -----------------------------------------------------------------------------------

def test_bad_config_and_inputs():
    with pytest.raises(UserError, match="heads"):
        SceneToTokenAdapter(AdapterConfig(width=10, heads=4), [8], (3, 4, 4), 8)
    with pytest.raises(UserError, match="lattice"):
        SceneToTokenAdapter(AdapterConfig(lattice=(0, 2, 2)), [8], (3, 4, 4), 8)
    adapter, dims, source = _build()
    with pytest.raises(ValueError, match="levels"):
        adapter(_levels(dims[:2], source))
    with pytest.raises(ValueError, match="level 0"):
        adapter([torch.randn(1, 2, 8, 8, dims[0])] + _levels(dims[1:], source, batch=1))


# --- WNM-2D prefix ----------------------------------------------------------------------------

def _latent_shape(recipe):
    m = recipe.model
    return (1 + (m.history - 1) // m.vae.temporal_stride,
            recipe.sim.height // m.vae.spatial_stride, recipe.sim.width // m.vae.spatial_stride)


@pytest.mark.parametrize("name,expected", [("smoke", 24), ("cpu", 24), ("paper", 450)])
def test_2d_prefix_length_equals_adapter_lattice(name, expected):
    recipe = load_recipe(name)
    m = recipe.model
    shape = _latent_shape(recipe)
    device = "meta" if name == "paper" else "cpu"
    with torch.device(device):
        prefix = RgbHistoryPrefix(m.vae.latent_channels, m.dit.patch, m.dit.dim)
        tokens = prefix(torch.zeros(1, m.vae.latent_channels, *shape))
    assert tokens.shape == (1, expected, m.dit.dim)
    assert expected == math.prod(m.adapter.lattice)
    assert prefix.token_grid(shape) == tuple(m.adapter.lattice)


def test_2d_prefix_tokens_are_row_major_patches():
    torch.manual_seed(0)
    prefix = RgbHistoryPrefix(3, (1, 2, 2), 5, fourier_bands=2)
    lat = torch.randn(2, 3, 2, 4, 6)
    tokens = prefix(lat)
    w, b = prefix.patch_embedding.weight, prefix.patch_embedding.bias  # [5, 3, 1, 2, 2]
    for t in range(2):
        for r in range(2):
            for c in range(3):
                patch = lat[:, :, t, 2 * r : 2 * r + 2, 2 * c : 2 * c + 2]
                hand = torch.einsum("bcyx,ocyx->bo", patch, w[:, :, 0]) + b
                assert torch.allclose(tokens[:, t * 6 + r * 3 + c], hand, atol=1e-5)


def test_2d_prefix_position_code_and_sharing():
    prefix = RgbHistoryPrefix(3, (1, 2, 2), 5, fourier_bands=2)
    with torch.no_grad():
        prefix.pos_embed.weight.normal_()
    lat = torch.zeros(1, 3, 2, 2, 2)
    tokens = prefix(lat)
    assert (tokens[0, 0] - tokens[0, 1]).abs().max() > 1e-3  # positions now differ
    expected = prefix.pos_embed(fourier_features(cell_centres((2, 1, 1)), 2)) + prefix.patch_embedding.bias
    assert torch.allclose(tokens[0], expected, atol=1e-6)
    conv = torch.nn.Conv3d(3, 5, (1, 2, 2), (1, 2, 2))
    shared = RgbHistoryPrefix(3, (1, 2, 2), 5, patch_embedding=conv)
    assert shared.patch_embedding is conv
    with pytest.raises(UserError, match="shared patch embedding"):
        RgbHistoryPrefix(4, (1, 2, 2), 5, patch_embedding=conv)


def test_2d_prefix_rejects_indivisible_grid():
    prefix = RgbHistoryPrefix(3, (1, 2, 2), 5)
    with pytest.raises(UserError, match="not divisible"):
        prefix(torch.zeros(1, 3, 2, 3, 4))
    with pytest.raises(ValueError, match="latents"):
        prefix(torch.zeros(1, 4, 2, 2, 2))


def test_adapter_and_prefix_share_token_order():
    # Token n of both prefixes is lattice cell (t, row, col) in row-major order.
    adapter, _, _ = _build()
    t, h, w = adapter.lattice
    centres = cell_centres((t, h, w))
    assert torch.allclose(centres[1 * h * w + 1 * w + 2], torch.tensor([1.5 / t, 1.5 / h, 2.5 / w]))
    assert dataclasses.is_dataclass(adapter.cfg)


def test_meta_build_materialises_from_a_state_dict():
    reference, dims, source = _build()
    recipe = load_recipe("smoke")
    with torch.device("meta"):
        lazy = SceneToTokenAdapter(recipe.model.adapter, dims, source, recipe.model.dit.dim)
    lazy = lazy.to_empty(device="cpu")
    lazy.load_state_dict(reference.state_dict())
    _randomise(reference.detail_head)  # make every stage matter for the comparison
    lazy.detail_head.load_state_dict(reference.detail_head.state_dict())
    levels = _levels(dims, source)
    assert torch.allclose(lazy(levels), reference(levels), atol=1e-6)
