"""DiT options of issue 25 (parts 2 and 4): Wan's zero-padded context, Wan2.1-I2V's separate image
cross-attention, the released code's action mask and DreamZero's action heads -- and that the
defaults build today's modules with today's numbers.

Nothing is downloaded: the hub is switched off before diffusers (the reference of the parity test)
is imported.
"""

from __future__ import annotations

import os

os.environ["HF_HUB_OFFLINE"] = "1"

import hashlib  # noqa: E402
import math  # noqa: E402
import tomllib  # noqa: E402
from dataclasses import replace  # noqa: E402
from pathlib import Path  # noqa: E402

import pytest  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from wnm3d_cli.errors import UserError  # noqa: E402
from wnm3d_cli.models.dit import (AttentionPlan, CrossAttention, SequenceLayout, WorldActionDiT,  # noqa: E402
                                  block_causal_mask, rope_angles, sinusoidal_embedding)
from wnm3d_cli.models.world_model import build_model  # noqa: E402
from wnm3d_cli.recipe import DitConfig, load_recipe, recipe_from_dict  # noqa: E402
from wnm3d_cli.weights import load_dit, open_tensors, write_sharded  # noqa: E402
from wnm3d_cli.weights.dit import diffusers_to_wan, save_dit, wan_state_dict, wan_to_diffusers  # noqa: E402

NEEDS_DIFFUSERS = "diffusers (the optional `parity` extra: pip install -e '.[parity]') is the reference implementation"
RECIPES = Path(__file__).parents[1] / "recipes"


def recipe_with(name: str, **tables: dict):
    """A bundled recipe with some of its tables' values replaced (``model_dit={...}`` edits [model.dit])."""
    table = tomllib.loads((RECIPES / f"{name}.toml").read_text())
    for dotted, values in tables.items():
        node = table
        for part in dotted.split("_"):
            node = node.setdefault(part, {})
        node.update(values)
    return recipe_from_dict(table)


def perturb(module: torch.nn.Module, seed: int, scale: float = 0.05) -> torch.nn.Module:
    """Random values everywhere (Wan zero-initialises the head and biases), from a seed of its own."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in module.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g, dtype=p.dtype))
    return module


def tiny_dit(cfg: DitConfig, clip_dim: int | None = None) -> WorldActionDiT:
    """The options' DiT at test size: 4 latent channels, 8 action dims, 2 blocks of 4 actions, a
    5 x 2 x 4 latent grid and a 1 x 2 x 2 prefix patch (clip_dim: Wan2.1-I2V's CLIP branch)."""
    kw = {} if clip_dim is None else {"clip_dim": clip_dim}
    return WorldActionDiT(cfg, 4, 8, 2, 4, (5, 2, 4), (1, 2, 2), **kw)


def tiny_inputs(seed: int, context_len: int) -> dict[str, torch.Tensor]:
    """One float64 sample for :func:`tiny_dit`: prefix, video latents, actions, block noise levels, context."""
    g = torch.Generator().manual_seed(seed)
    return {"prefix": torch.randn(1, 4, 32, generator=g, dtype=torch.float64),
            "video": torch.randn(1, 4, 5, 2, 4, generator=g, dtype=torch.float64),
            "actions": torch.randn(1, 8, 8, generator=g, dtype=torch.float64),
            "sigma_blocks": torch.rand(1, 3, generator=g, dtype=torch.float64),
            "context": torch.randn(1, context_len, 16, generator=g, dtype=torch.float64)}


# ---- the defaults are today's ------------------------------------------------------------------

# Measured with the code before these options existed (every parameter perturbed with seed 11, inputs
# from seed 5, float64): the state dict's names and shapes, and the velocities' sum and sum of squares
# for the conditional and the null condition.
TODAY = {
    "smoke": ("84ccc9888cf4ccf153d8dee4297ed63f7428485b67173eb879aaadbd8fbd6caf", 581,
              (-21.349712850152272, 709.9130381835535), (18.494419584608167, 1142.807141626119),
              (-16.70885315849752, 713.5389405030386), (21.964038437104122, 1108.0723593570717)),
    "cpu": ("76ee9dc511d07ec5ccf5352d3f1edc2835ff999be7ebaf1970e30610c609565a", 668,
            (486.8618609118432, 9220.92218877279), (168.88160207124076, 4206.373056602346),
            (487.740966274936, 9537.190480769268), (155.02752009855493, 3960.348289829657)),
}


@pytest.mark.parametrize("name", ["smoke", "cpu"])
def test_defaults_build_todays_modules_and_numbers(name):
    recipe = load_recipe(name)
    m = recipe.model
    assert (m.dit.image_attention, m.dit.block_mask, m.dit.action_layout, m.context.padding) == \
        ("joint", "paper", "project", "masked")
    model = perturb(build_model(recipe, "cpu", seed=0).double().eval(), 11)
    digest, count, *expected = TODAY[name]
    keys = "\n".join(f"{k}:{list(v.shape)}" for k, v in model.state_dict().items())
    assert hashlib.sha256(keys.encode()).hexdigest() == digest and len(model.state_dict()) == count
    g = torch.Generator().manual_seed(5)
    b, dit = 2, model.dit
    prefix = torch.randn(b, dit.layout.n_prefix, m.dit.dim, generator=g, dtype=torch.float64)
    video = torch.randn(b, m.vae.latent_channels, *model.latent_shape, generator=g, dtype=torch.float64)
    actions = torch.randn(b, dit.layout.n_action, m.action_width, generator=g, dtype=torch.float64)
    sigma = torch.rand(b, 1 + m.blocks, generator=g, dtype=torch.float64)
    frame = torch.rand(b, 3, recipe.sim.height, recipe.sim.width, generator=g, dtype=torch.float64) * 2 - 1
    tokens, mask = model.tokenize(["walk past the sofa and stop at the kitchen door", "turn left"])
    with torch.no_grad():
        ctx = model.encode_context(frame, tokens, mask)
        outputs = [*model.velocity(prefix, ctx, video, actions, sigma),
                   *model.velocity(prefix, ctx.without_instruction(), video, actions, sigma)]
    for out, (total, squares) in zip(outputs, expected):
        assert math.isclose(out.sum().item(), total, rel_tol=1e-9, abs_tol=1e-9)
        assert math.isclose(out.pow(2).sum().item(), squares, rel_tol=1e-9)


# ---- the mask of the released code -------------------------------------------------------------

# [P P | V0 | V1 V1 | V2 V2 | A1 | A2]: two prefix tokens, V_0 of one token, two blocks of two visual
# tokens and one action token each. Rows are queries, columns keys.
LAYOUT = SequenceLayout(n_prefix=2, n_v0=1, n_visual_per_block=2, n_action_per_block=1, blocks=2)
PAPER = [
    [1, 1, 0, 0, 0, 0, 0, 0, 0],  # P
    [1, 1, 0, 0, 0, 0, 0, 0, 0],  # P
    [1, 1, 1, 0, 0, 0, 0, 0, 0],  # V0
    [1, 1, 1, 1, 1, 0, 0, 1, 0],  # V1
    [1, 1, 1, 1, 1, 0, 0, 1, 0],  # V1
    [1, 1, 1, 1, 1, 1, 1, 1, 1],  # V2: every group of blocks <= 2, A1 included
    [1, 1, 1, 1, 1, 1, 1, 1, 1],  # V2
    [1, 1, 1, 1, 1, 0, 0, 1, 0],  # A1
    [1, 1, 1, 1, 1, 1, 1, 1, 1],  # A2
]
DREAMZERO = [
    [1, 1, 0, 0, 0, 0, 0, 0, 0],  # P
    [1, 1, 0, 0, 0, 0, 0, 0, 0],  # P
    [1, 1, 1, 0, 0, 0, 0, 0, 0],  # V0
    [1, 1, 1, 1, 1, 0, 0, 1, 0],  # V1: its own block's actions
    [1, 1, 1, 1, 1, 0, 0, 1, 0],  # V1
    [1, 1, 1, 1, 1, 1, 1, 0, 1],  # V2: A2 only, not A1
    [1, 1, 1, 1, 1, 1, 1, 0, 1],  # V2
    [1, 1, 1, 1, 1, 0, 0, 1, 0],  # A1
    [1, 1, 1, 1, 1, 1, 1, 0, 1],  # A2: actions of its own block only
]


def test_masks_equal_hand_written_matrices():
    assert torch.equal(block_causal_mask(LAYOUT), torch.tensor(PAPER, dtype=torch.bool))
    assert torch.equal(block_causal_mask(LAYOUT, rule="dreamzero"), torch.tensor(DREAMZERO, dtype=torch.bool))


@pytest.mark.parametrize("layout", [LAYOUT, SequenceLayout(24, 8, 16, 8, 4), SequenceLayout(450, 50, 100, 8, 4)])
def test_dreamzero_mask_causality_invariants(layout):
    paper, dz = block_causal_mask(layout), block_causal_mask(layout, rule="dreamzero")
    ids = layout.block_ids()
    action = torch.arange(layout.total) >= layout.n_prefix + layout.n_visual
    assert not (dz & ~paper).any()  # only takes keys away
    assert not (dz & (ids[None, :] > ids[:, None])).any()  # nothing from a later block
    assert torch.equal(dz[:, ~action], paper[:, ~action])  # prefix and visual keys as the paper
    same_block = ids[None, :] == ids[:, None]
    assert torch.equal(dz[:, action], same_block[:, action])  # action keys: own block only, both modalities
    assert dz.diagonal().all()


def test_dreamzero_mask_cuts_earlier_actions_from_later_blocks():
    """One layer: block 2's outputs see block-1 actions under the paper's rule, not under the released code's."""
    cfg = DitConfig(dim=32, layers=1, heads=2, ffn_dim=64, freq_dim=16, text_dim=16, text_len=6, image_tokens=2,
                    action_hidden=16)
    x = tiny_inputs(3, context_len=6)
    moved = dict(x, actions=x["actions"].clone())
    moved["actions"][:, :4] += 1.0  # action block 1
    for rule, reaches in (("paper", True), ("dreamzero", False)):
        torch.manual_seed(0)
        dit = perturb(tiny_dit(replace(cfg, block_mask=rule)).double(), 1)
        v, a = dit(**x)
        v2, a2 = dit(**moved)
        changed = max((v[:, :, 3:] - v2[:, :, 3:]).abs().max().item(), (a[:, 4:] - a2[:, 4:]).abs().max().item())
        assert (changed > 1e-6) == reaches, rule
        assert torch.equal(v[:, :, :1], v2[:, :, :1])  # V_0 sees no action under either rule
        if rule == "dreamzero":
            cache = dit.prepare(x["prefix"], x["context"])
            vc, ac = dit.forward_cached(cache, x["video"], x["actions"], x["sigma_blocks"])
            dit.attention_impl = "dense"
            vd, ad = dit(**x)
            assert all(torch.allclose(p, q, atol=1e-12) for p, q in ((v, vc), (a, ac), (v, vd), (a, ad)))


# ---- separate image cross-attention --------------------------------------------------------------


def attend(q, k, v, visible=None):
    """softmax(q k^T / sqrt(d)) v per head, by hand ([B, H, S, D]); ``visible`` [B, L] hides keys."""
    scores = q @ k.transpose(-1, -2) / math.sqrt(q.shape[-1])
    if visible is not None:
        scores = scores.masked_fill(~visible[:, None, None, :], float("-inf"))
    return scores.softmax(-1) @ v


def test_separate_image_attention_is_text_attention_plus_image_attention():
    dim, heads, n_img, n_text = 24, 3, 4, 6
    torch.manual_seed(0)
    attn = perturb(CrossAttention(dim, heads, 1e-6, image_tokens=n_img).double(), 2)
    g = torch.Generator().manual_seed(4)
    x = torch.randn(2, 5, dim, generator=g, dtype=torch.float64)
    context = torch.randn(2, n_img + n_text, dim, generator=g, dtype=torch.float64)
    visible = torch.ones(2, n_img + n_text, dtype=torch.bool)
    visible[0, n_img + 3:] = False  # sample 0: half its text hidden
    visible[1, n_img:] = False  # sample 1: no text at all (the masked null condition)

    def heads_of(t):
        return t.view(2, -1, heads, dim // heads).transpose(1, 2)

    q = heads_of(attn.norm_q(attn.q(x)))
    img, text = context[:, :n_img], context[:, n_img:]
    image_term = attend(q, heads_of(attn.norm_k_img(attn.k_img(img))), heads_of(attn.v_img(img)))
    k, v = heads_of(attn.norm_k(attn.k(text))), heads_of(attn.v(text))
    with torch.no_grad():
        for mask in (None, visible):
            out = attn(x, attn.project_context(context), None if mask is None else mask[:, None, None, :])
            if mask is None:
                text_term = attend(q, k, v)
            else:  # a sample with no visible text gets no text term
                text_term = torch.stack([attend(q[:1], k[:1], v[:1], mask[:1, n_img:])[0], torch.zeros_like(q[1])])
            by_hand = attn.o((text_term + image_term).transpose(1, 2).flatten(2))
            assert torch.allclose(out, by_hand, atol=1e-12)
    names = {n for n, _ in attn.named_parameters()}
    assert {"k_img.weight", "k_img.bias", "v_img.weight", "v_img.bias", "norm_k_img.weight"} <= names


def test_separate_image_attention_splits_the_embedded_context_at_image_tokens():
    """With embedded encoders the image tokens arrive first inside the context; their keys are k_img's."""
    cfg = DitConfig(dim=32, layers=1, heads=2, ffn_dim=64, freq_dim=16, text_dim=16, text_len=6, image_tokens=3,
                    action_hidden=16, image_attention="separate")
    torch.manual_seed(0)
    dit = perturb(tiny_dit(cfg).double(), 1)
    x = tiny_inputs(2, context_len=9)
    same_image = x["context"].clone()
    same_image[:, :3] = same_image[:, :1]  # three equal image tokens: any image keys give a uniform softmax

    def run_with_and_without_image_keys(context):
        v, _ = dit(**dict(x, context=context))
        attn = dit.blocks[0].cross_attn
        saved = attn.k_img.weight.detach().clone()
        with torch.no_grad():
            attn.k_img.weight.mul_(-3.0)
        v2, _ = dit(**dict(x, context=context))
        with torch.no_grad():
            attn.k_img.weight.copy_(saved)
        return (v - v2).abs().max().item()

    with torch.no_grad():
        assert run_with_and_without_image_keys(same_image) < 1e-12  # k_img reads the first 3 tokens only ...
        assert run_with_and_without_image_keys(x["context"]) > 1e-6  # ... and those alone
    with pytest.raises(ValueError, match="image_tokens"):  # CLIP tokens must be the count the split assumes
        clip_dit = tiny_dit(cfg, clip_dim=12).double()
        clip_dit(**x, clip=torch.zeros(1, 5, 12, dtype=torch.float64))


# ---- Wan's zero-padded context and its null condition --------------------------------------------


def test_wan_zero_padding_of_the_embedded_context_and_its_null_condition():
    recipe = recipe_with("smoke", model_context={"padding": "wan-zeros"})
    model = perturb(build_model(recipe, "cpu", seed=0).double().eval(), 3)
    n_img = recipe.model.dit.image_tokens
    tokens, mask = model.tokenize(["go through the door and stop by the bed", "turn right"])
    frame = torch.rand(2, 3, recipe.sim.height, recipe.sim.width, dtype=torch.float64) * 2 - 1
    ctx = model.encode_context(frame, tokens, mask)
    text = ctx.tokens[:, n_img:]
    assert ctx.mask is None and ctx.instruction_start == n_img
    assert (text[~mask] == 0).all() and (text[mask].abs().sum(-1) > 0).all()  # zeros after the real tokens
    # the null instruction: the empty prompt (<bos><eos>) through the same encoder, zero-padded
    assert ctx.null_text.shape == (1, recipe.model.dit.text_len, recipe.model.dit.text_dim)
    assert (ctx.null_text[0, :2].abs().sum(-1) > 0).all() and (ctx.null_text[0, 2:] == 0).all()
    null = ctx.without_instruction()
    assert null.mask is None and torch.equal(null.tokens[:, :n_img], ctx.tokens[:, :n_img])
    assert torch.equal(null.tokens[:, n_img:], ctx.null_text.expand(2, -1, -1))
    some = ctx.without_instruction(torch.tensor([False, True]))
    assert torch.equal(some.tokens[0], ctx.tokens[0]) and torch.equal(some.tokens[1], null.tokens[1])
    # the DiT attends to every position: no key mask, and the zeros are tokens like any other
    g = torch.Generator().manual_seed(1)
    dit = model.dit
    prefix = torch.randn(2, dit.layout.n_prefix, recipe.model.dit.dim, generator=g, dtype=torch.float64)
    video = torch.randn(2, recipe.model.vae.latent_channels, *model.latent_shape, generator=g, dtype=torch.float64)
    actions = torch.randn(2, dit.layout.n_action, recipe.model.action_width, generator=g, dtype=torch.float64)
    sigma = torch.rand(2, 1 + recipe.model.blocks, generator=g, dtype=torch.float64)
    with torch.no_grad():
        v, a = model.velocity(prefix, ctx, video, actions, sigma)
        all_visible = torch.ones(ctx.tokens.shape[:2], dtype=torch.bool)
        assert all(torch.allclose(p, q, atol=1e-12) for p, q in
                   zip((v, a), dit(prefix, video, actions, sigma, ctx.tokens, all_visible)))
        masked, _ = dit(prefix, video, actions, sigma, ctx.tokens, torch.cat([all_visible[:, :n_img], mask], 1))
        assert (masked - v).abs().max() > 1e-6  # attending to the zero padding is not the same as masking it
        vu, au = model.velocity(prefix, null, video, actions, sigma)
        fn, uncond_fn = model.velocity_fn(prefix, ctx), model.velocity_fn(prefix, ctx, unconditional=True)
        paired, paired_uncond = model.paired_velocity_fns(prefix, ctx, 5.0)
        for got in (fn(video, actions, sigma), paired(video, actions, sigma)):
            assert torch.allclose(got[0], v, atol=1e-10) and torch.allclose(got[1], a, atol=1e-10)
        for got in (uncond_fn(video, actions, sigma), paired_uncond(video, actions, sigma)):
            assert torch.allclose(got[0], vu, atol=1e-10) and torch.allclose(got[1], au, atol=1e-10)
    assert (vu - v).abs().max() > 1e-6
    # the masked default keeps its keys: the padding style changes no module
    assert model.state_dict().keys() == build_model(load_recipe("smoke"), "meta").state_dict().keys()


def paper_like(**dit):
    """Smoke dims with the paper's context: external umT5 / CLIP inputs, Wan padding, separate image attention."""
    return recipe_with("smoke", model_context={"kind": "umt5-clip", "padding": "wan-zeros"},
                       model_dit={"image_tokens": 257, "image_attention": "separate", **dit})


def test_wan_zero_padding_of_external_embeddings_and_the_null_prompt():
    recipe = paper_like()
    model = perturb(build_model(recipe, "cpu", seed=0).double().eval(), 4)
    length, width = recipe.model.dit.text_len, recipe.model.dit.text_dim
    g = torch.Generator().manual_seed(6)
    text = torch.randn(2, length, width, generator=g, dtype=torch.float64)  # garbage past each prompt's length
    mask = torch.arange(length)[None, :] < torch.tensor([[9], [4]])
    clip = torch.randn(2, 257, 1280, generator=g, dtype=torch.float64)
    empty = torch.randn(1, length, width, generator=g, dtype=torch.float64)  # umT5(""): one real token (</s>)
    empty_mask = torch.arange(length)[None, :] < 1
    with pytest.raises(ValueError, match="null_text_embeddings"):
        model.encode_context(text_embeddings=text, text_mask=mask, clip_tokens=clip)
    ctx = model.encode_context(text_embeddings=text, text_mask=mask, clip_tokens=clip,
                               null_text_embeddings=empty, null_text_mask=empty_mask)
    assert ctx.mask is None and torch.equal(ctx.tokens[mask], text[mask]) and (ctx.tokens[~mask] == 0).all()
    null = ctx.without_instruction()
    assert torch.equal(null.tokens[:, 0], empty[:, 0].expand(2, -1)) and (null.tokens[:, 1:] == 0).all()
    assert torch.equal(null.clip, clip)  # the image condition stays
    g = torch.Generator().manual_seed(7)
    dit = model.dit
    prefix = torch.randn(2, dit.layout.n_prefix, recipe.model.dit.dim, generator=g, dtype=torch.float64)
    video = torch.randn(2, recipe.model.vae.latent_channels, *model.latent_shape, generator=g, dtype=torch.float64)
    actions = torch.randn(2, dit.layout.n_action, recipe.model.action_width, generator=g, dtype=torch.float64)
    sigma = torch.rand(2, 1 + recipe.model.blocks, generator=g, dtype=torch.float64)
    with torch.no_grad():
        v, _ = model.velocity(prefix, ctx, video, actions, sigma)
        vc, _ = model.velocity_fn(prefix, ctx)(video, actions, sigma)
        vu, _ = model.velocity_fn(prefix, ctx, unconditional=True)(video, actions, sigma)
    assert torch.allclose(v, vc, atol=1e-10) and (v - vu).abs().max() > 1e-6
    with pytest.raises(UserError, match="257"):
        build_model(paper_like(image_tokens=9), "meta")


def test_masked_null_condition_with_separate_image_attention_keeps_the_image_term():
    """Masked padding + separate image attention: the dropped instruction leaves the image softmax alone."""
    recipe = recipe_with("smoke", model_dit={"image_attention": "separate"})
    model = perturb(build_model(recipe, "cpu", seed=0).double().eval(), 5)
    tokens, mask = model.tokenize(["go to the kitchen", "stop"])
    frame = torch.rand(2, 3, recipe.sim.height, recipe.sim.width, dtype=torch.float64) * 2 - 1
    ctx = model.encode_context(frame, tokens, mask)
    null = ctx.without_instruction()
    assert not null.mask[:, ctx.instruction_start:].any()
    g = torch.Generator().manual_seed(8)
    dit = model.dit
    prefix = torch.randn(2, dit.layout.n_prefix, recipe.model.dit.dim, generator=g, dtype=torch.float64)
    video = torch.randn(2, recipe.model.vae.latent_channels, *model.latent_shape, generator=g, dtype=torch.float64)
    actions = torch.randn(2, dit.layout.n_action, recipe.model.action_width, generator=g, dtype=torch.float64)
    sigma = torch.rand(2, 1 + recipe.model.blocks, generator=g, dtype=torch.float64)
    with torch.no_grad():
        vu, au = model.velocity(prefix, null, video, actions, sigma)
        other = replace(null, tokens=null.tokens.clone())
        other.tokens[:, ctx.instruction_start:] += 5.0  # hidden text: nothing changes
        vo, ao = model.velocity(prefix, other, video, actions, sigma)
    assert torch.isfinite(vu).all() and torch.isfinite(au).all()
    assert torch.equal(vu, vo) and torch.equal(au, ao)


# ---- DreamZero's action heads ----------------------------------------------------------------------

DZ = DitConfig(dim=32, layers=2, heads=2, ffn_dim=64, freq_dim=16, text_dim=16, text_len=6, image_tokens=3,
               action_hidden=24, action_layout="dreamzero", image_attention="separate")


def dreamzero_dit(seed: int) -> WorldActionDiT:
    torch.manual_seed(seed)
    return perturb(tiny_dit(DZ, clip_dim=12), seed + 100)


def test_dreamzero_action_encoder_and_decoder_layout_and_values():
    dit = dreamzero_dit(0).double()
    d, w, h = DZ.dim, 8, DZ.action_hidden
    shapes = {k: tuple(v.shape) for k, v in dit.state_dict().items() if k.startswith("action_")}
    assert shapes == {"action_encoder.W1.W": (1, w, d), "action_encoder.W1.b": (1, d),
                      "action_encoder.W2.W": (1, 2 * d, d), "action_encoder.W2.b": (1, d),
                      "action_encoder.W3.W": (1, d, d), "action_encoder.W3.b": (1, d),
                      "action_decoder.layer1.W": (1, d, h), "action_decoder.layer1.b": (1, h),
                      "action_decoder.layer2.W": (1, h, w), "action_decoder.layer2.b": (1, w)}
    g = torch.Generator().manual_seed(9)
    actions = torch.randn(2, 8, w, generator=g, dtype=torch.float64)
    t = torch.rand(2, 8, generator=g, dtype=torch.float64) * 1000
    e, p = dit.action_encoder, {k: v[0] for k, v in dit.state_dict().items()}
    half = d // 2
    angle = t[..., None] * torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float64) / half)
    tau = torch.cat([torch.sin(angle), torch.cos(angle)], -1)  # [sin | cos]
    hidden = torch.cat([actions @ p["action_encoder.W1.W"] + p["action_encoder.W1.b"], tau], -1)
    hidden = F.silu(hidden @ p["action_encoder.W2.W"] + p["action_encoder.W2.b"])
    expected = hidden @ p["action_encoder.W3.W"] + p["action_encoder.W3.b"]
    assert torch.allclose(e(actions, t), expected, atol=1e-12)
    tokens = torch.randn(2, 8, d, generator=g, dtype=torch.float64)
    decoded = F.relu(tokens @ p["action_decoder.layer1.W"] + p["action_decoder.layer1.b"])
    decoded = decoded @ p["action_decoder.layer2.W"] + p["action_decoder.layer2.b"]
    assert torch.allclose(dit.action_decoder(tokens, None, None), decoded, atol=1e-12)
    assert torch.allclose(sinusoidal_embedding(d, t, sin_first=True), tau, atol=1e-12)
    # through the whole DiT
    x = {"prefix": torch.randn(2, 4, d, generator=g, dtype=torch.float64),
         "video": torch.randn(2, 4, 5, 2, 4, generator=g, dtype=torch.float64), "actions": actions,
         "sigma_blocks": torch.rand(2, 3, generator=g, dtype=torch.float64),
         "context": torch.randn(2, 6, 16, generator=g, dtype=torch.float64),
         "clip": torch.randn(2, 3, 12, generator=g, dtype=torch.float64)}
    v, a = dit(**x)
    assert v.shape == x["video"].shape and a.shape == actions.shape and a.abs().mean() > 1e-3


def test_dreamzero_checkpoint_naming_round_trip(tmp_path):
    """A DreamZero policy file (the DiT under action_head.model., the policy's other parts beside it) loads."""
    source = dreamzero_dit(1)
    index = save_dit(source, tmp_path / "saved", naming="dreamzero", max_shard_bytes=60_000)
    assert index.name == "model.safetensors.index.json"
    state = {"action_head.model." + k: v.detach() for k, v in source.state_dict().items()}
    assert set(state) == set(open_tensors(index).keys())
    # DreamZero's proprioceptive-state pathway and the policy's encoders are not the project DiT's
    extra = {"action_head.model.state_encoder.layer1.W": torch.zeros(1, 64, 24),
             "action_head.model.state_cond_proj.0.weight": torch.zeros(256, 64),
             "action_head.vae.model.conv1.weight": torch.zeros(2, 2),
             "action_head.text_encoder.blocks.0.attn.q.weight": torch.zeros(2, 2)}
    write_sharded({**state, **extra}, tmp_path / "policy", "model", max_shard_bytes=60_000)
    target = dreamzero_dit(2)
    report = load_dit(target, tmp_path / "policy")
    assert report.ok and report.naming == "dreamzero" and report.loaded == len(state)
    assert report.ignored == {"action_head.model.state_encoder": 1, "action_head.model.state_cond_proj": 1,
                              "action_head.vae": 1, "action_head.text_encoder": 1}
    assert "not used: " in report.line() and "action_head.model.state_encoder (1 tensors)" in report.line()
    assert all(torch.equal(target.state_dict()[k], v) for k, v in source.state_dict().items())
    # diffusers naming carries the separate image attention as attn2.add_k_proj / add_v_proj / norm_added_k
    names = {wan_to_diffusers(k) for k in source.state_dict()}
    assert {"blocks.0.attn2.add_k_proj.weight", "blocks.0.attn2.add_v_proj.bias",
            "blocks.0.attn2.norm_added_k.weight"} <= names
    assert all(diffusers_to_wan(wan_to_diffusers(k)) == k for k in source.state_dict())
    save_dit(source, tmp_path / "diffusers", naming="diffusers", max_shard_bytes=60_000)
    again = dreamzero_dit(3)
    assert load_dit(again, tmp_path / "diffusers").ok
    assert all(torch.equal(again.state_dict()[k], v) for k, v in source.state_dict().items())


def test_ti2v_file_fills_a_separate_attention_dit_with_img_emb_starting_random(tmp_path):
    """TI2V-5B has no CLIP branch: the random prefix img_emb lets each block's k_img / v_img / norm_k_img start
    from initialisation too, and without it the load is refused."""
    source, target = dreamzero_dit(4), dreamzero_dit(5)
    ti2v = wan_state_dict(source)
    assert not any("_img" in k or k.startswith("img_emb") for k in ti2v)
    write_sharded(ti2v, tmp_path / "ti2v", max_shard_bytes=60_000)
    with pytest.raises(UserError, match="missing"):
        load_dit(target, tmp_path / "ti2v", random_prefixes=("action_encoder", "action_decoder"))
    report = load_dit(target, tmp_path / "ti2v", random_prefixes=("action_encoder", "action_decoder", "img_emb"))
    assert report.ok and report.random == {"action_encoder": 6, "action_decoder": 4, "img_emb": 8,
                                           "blocks.*.cross_attn.k_img": 4, "blocks.*.cross_attn.v_img": 4,
                                           "blocks.*.cross_attn.norm_k_img": 2}
    assert all(torch.equal(target.state_dict()[k], v) for k, v in ti2v.items())


# ---- parity of the I2V block with diffusers --------------------------------------------------------

I2V = DitConfig(dim=48, layers=2, heads=2, ffn_dim=96, freq_dim=32, text_dim=24, text_len=512, image_tokens=4,
                action_hidden=16, image_attention="separate")
CLIP_DIM, LATENT_C, FRAMES, LAT_H, LAT_W = 12, 4, 3, 4, 4


def test_i2v_block_and_head_match_diffusers_float64():
    """Wan2.1-I2V's layout (img_emb + separate image attention) against diffusers' WanTransformer3DModel with
    image_dim and added_kv_proj_dim set; same weights through diffusers' own converter, float64.

    diffusers splits the image tokens off as everything before the last 512 context tokens, so the text
    is 512 tokens long here; its LayerNorms run in float32, which sets the tolerance.
    """
    diffusers = pytest.importorskip("diffusers", reason=NEEDS_DIFFUSERS)
    from diffusers.loaders.single_file_utils import convert_wan_transformer_to_diffusers

    torch.manual_seed(0)
    dit = perturb(WorldActionDiT(I2V, LATENT_C, 8, 2, 2, (FRAMES, LAT_H, LAT_W), (1, 2, 2), clip_dim=CLIP_DIM), 7)
    dit = dit.double().eval()
    reference = diffusers.WanTransformer3DModel(
        patch_size=tuple(I2V.patch), num_attention_heads=I2V.heads, attention_head_dim=I2V.dim // I2V.heads,
        in_channels=LATENT_C, out_channels=LATENT_C, text_dim=I2V.text_dim, freq_dim=I2V.freq_dim,
        ffn_dim=I2V.ffn_dim, num_layers=I2V.layers, cross_attn_norm=True, qk_norm="rms_norm_across_heads",
        eps=I2V.eps, image_dim=CLIP_DIM, added_kv_proj_dim=I2V.dim).double().eval()
    wan = {k: v for k, v in dit.state_dict().items() if not k.startswith(("action_encoder", "action_decoder"))}
    converted = convert_wan_transformer_to_diffusers(dict(wan))
    assert {wan_to_diffusers(k) for k in wan} == set(converted)  # our table is diffusers' converter
    result = reference.load_state_dict(converted, strict=True)
    assert not result.missing_keys and not result.unexpected_keys
    g = torch.Generator().manual_seed(1)
    video = torch.randn(1, LATENT_C, FRAMES, LAT_H, LAT_W, generator=g, dtype=torch.float64)
    text = torch.randn(1, I2V.text_len, I2V.text_dim, generator=g, dtype=torch.float64)
    clip = torch.randn(1, I2V.image_tokens, CLIP_DIM, generator=g, dtype=torch.float64)
    timestep = torch.tensor([611.0], dtype=torch.float64)
    grid = (FRAMES, LAT_H // 2, LAT_W // 2)
    tokens = math.prod(grid)
    f, h, w = grid
    pos = torch.stack(torch.meshgrid(torch.arange(f), torch.arange(h), torch.arange(w), indexing="ij"), -1)
    angles = rope_angles(pos.reshape(-1, 3).double(), I2V.dim // I2V.heads)
    freqs = torch.polar(torch.ones_like(angles), angles).to(torch.complex128).unsqueeze(1)
    plan, groups = AttentionPlan(0, None, None), torch.zeros(tokens, dtype=torch.long)
    with torch.no_grad():
        x = torch.randn(1, tokens, I2V.dim, generator=g, dtype=torch.float64)
        temb = torch.randn(1, 6, I2V.dim, generator=g, dtype=torch.float64) * 0.1
        ctx = torch.randn(1, I2V.image_tokens + I2V.text_len, I2V.dim, generator=g, dtype=torch.float64)
        ours, _, _ = dit.blocks[0](x, temb[:, None], groups, freqs, plan, ctx, None, dense=True)
        theirs = reference.blocks[0](x, ctx, temb, reference.rope(video))
        block_diff = (ours - theirs).abs().max().item()
        hidden = dit._patchify(video)
        emb = dit.time_embedding(sinusoidal_embedding(I2V.freq_dim, timestep))
        proj = dit.time_projection(emb).unflatten(-1, (6, I2V.dim))
        context, context_mask = dit.embed_context(text, None, clip)
        assert context_mask is None and context.shape[1] == I2V.image_tokens + I2V.text_len
        for block in dit.blocks:
            hidden, _, _ = block(hidden, proj[:, None], groups, freqs, plan, context, context_mask, dense=True)
        ours_out = dit._unpatchify(dit.head(hidden, emb[:, None], groups), grid)
        theirs_out = reference(video, timestep, text, encoder_hidden_states_image=clip, return_dict=False)[0]
        head_diff = (ours_out - theirs_out).abs().max().item()
    print(f"I2V parity (float64): block max |diff| {block_diff:.2e}, head output max |diff| {head_diff:.2e} "
          f"(output scale {theirs_out.abs().max().item():.2f})")
    assert ours_out.shape == theirs_out.shape
    assert block_diff < 1e-5 and head_diff < 1e-5
