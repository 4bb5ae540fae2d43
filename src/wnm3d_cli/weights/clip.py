"""CLIP ViT-H/14 image-tower weights into transformers' ``CLIPVisionModel``: the current frame's 257 tokens.

At paper scale (``model.context.kind = "umt5-clip"``) the current frame I_t enters the DiT as CLIP
tokens [B, 257, 1280] through Wan2.1-I2V's ``img_emb``. Wan2.1 takes them from the image tower of
``models_clip_open-clip-xlm-roberta-large-vit-huge-14.pth`` (open_clip's xlm-roberta-large-ViT-H-14,
converted to the module names of Wan2.1's ``wan/modules/clip.py``), and takes them before the last
block: the output of blocks 0..30 of 32, the hidden state of block -2, neither the final norm nor the
projection applied (:func:`image_tokens`). The tower is run as transformers' module; the tables
below rename onto it, with open_clip's own checkpoint naming read as well.

Below ``visual.``, Wan / open_clip -> transformers (below the vision transformer):

- ``patch_embedding`` / ``conv1`` -> ``embeddings.patch_embedding`` (no bias: the tower has a pre-norm)
- ``cls_embedding`` [1, 1, D] / ``class_embedding`` [D] -> ``embeddings.class_embedding`` [D]
- ``pos_embedding`` [1, 257, D] / ``positional_embedding`` [257, D] -> ``embeddings.position_embedding.weight``
- ``pre_norm`` / ``ln_pre`` -> ``pre_layrnorm`` (transformers' spelling); ``post_norm`` / ``ln_post`` ->
  ``post_layernorm``
- ``transformer.i`` / ``transformer.resblocks.i`` -> ``encoder.layers.i``, and inside a block ``norm1`` /
  ``ln_1`` -> ``layer_norm1``, ``attn.to_qkv`` / ``attn.in_proj_*`` (q, k, v stacked along the output
  rows) -> ``self_attn.q_proj``, ``k_proj``, ``v_proj``; ``attn.proj`` / ``attn.out_proj`` ->
  ``self_attn.out_proj``, ``norm2`` / ``ln_2`` -> ``layer_norm2``, ``mlp.0`` / ``mlp.c_fc`` -> ``mlp.fc1``,
  ``mlp.2`` / ``mlp.c_proj`` -> ``mlp.fc2``

What the image tokens never use -- the text tower (``textual.*`` / ``text.*``), the logit scale and the
image projection (``visual.head`` / ``visual.proj``) -- is left out and counted in the report's "not
used". A transformers-named file (a diffusers Wan2.1-I2V pipeline's ``image_encoder/``) loads by the
identity, its ``visual_projection`` likewise unused. The MLP's GELU is the exact one (Wan: ``activation
= 'gelu'`` for ViT-H; transformers: ``hidden_act = "gelu"``).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..errors import UserError
from .files import DerivedFile, TensorFile, open_tensors, pipeline_subfolder
from .hf import building, require_transformers
from .load import LoadReport, load_mapped, rename_path

# open_clip's xlm-roberta-large-ViT-H-14 image tower (Wan2.1's clip_xlm_roberta_vit_h_14), in CLIPVisionConfig's terms
VIT_H_14 = {"hidden_size": 1280, "intermediate_size": 5120, "num_hidden_layers": 32, "num_attention_heads": 16,
            "image_size": 224, "patch_size": 14, "hidden_act": "gelu", "layer_norm_eps": 1e-5}
# the normalisation Wan applies to [0, 1] pixels before the tower (OpenAI CLIP's)
MEAN = (0.48145466, 0.4578275, 0.40821073)
STD = (0.26862954, 0.26130258, 0.27577711)
TOWER = "visual."
PROJECTIONS = ("q_proj", "k_proj", "v_proj")  # the order of the stacked rows


@dataclass(frozen=True)
class Layout:
    """Where a checkpoint naming keeps the vision tower's parts (keys below ``visual.``)."""

    block: str  # a block's path, "{}" standing for its index
    top: dict[str, str]  # module path -> transformers' path, outside the blocks
    inner: dict[str, str]  # module path -> transformers' path, inside a block
    fused: dict[str, str]  # leaf inside a block holding q, k, v stacked -> "weight" or "bias"
    class_embedding: str
    position_embedding: str
    projection: str
    batched: bool  # class and position embeddings stored with leading singleton dims ([1, 1, D], [1, N, D])
    pattern: re.Pattern = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        regex = "^" + re.escape(self.block).replace(r"\{\}", r"(\d+)") + "(.+)$"
        object.__setattr__(self, "pattern", re.compile(regex))


LAYOUTS = {
    "wan": Layout(
        block="transformer.{}.",
        top={"patch_embedding": "embeddings.patch_embedding", "pre_norm": "pre_layrnorm",
             "post_norm": "post_layernorm"},
        inner={"norm1": "layer_norm1", "attn.proj": "self_attn.out_proj", "norm2": "layer_norm2",
               "mlp.0": "mlp.fc1", "mlp.2": "mlp.fc2"},
        fused={"attn.to_qkv.weight": "weight", "attn.to_qkv.bias": "bias"},
        class_embedding="cls_embedding", position_embedding="pos_embedding", projection="head", batched=True),
    "open_clip": Layout(
        block="transformer.resblocks.{}.",
        top={"conv1": "embeddings.patch_embedding", "ln_pre": "pre_layrnorm", "ln_post": "post_layernorm"},
        inner={"ln_1": "layer_norm1", "attn.out_proj": "self_attn.out_proj", "ln_2": "layer_norm2",
               "mlp.c_fc": "mlp.fc1", "mlp.c_proj": "mlp.fc2"},
        fused={"attn.in_proj_weight": "weight", "attn.in_proj_bias": "bias"},
        class_embedding="class_embedding", position_embedding="positional_embedding", projection="proj",
        batched=False),
}
CLASS, POSITION = "embeddings.class_embedding", "embeddings.position_embedding.weight"
# what a transformers CLIP file holds beside the vision tower
_HF_UNUSED = ("text_model", "text_projection", "visual_projection", "logit_scale")
_HF_LAYER = re.compile(r"^encoder\.layers\.(\d+)\.(.+)$")


def module_prefix(vision: nn.Module) -> str:
    """``"vision_model."`` where transformers keeps the tower under it (before version 5), else ``""``."""
    return "vision_model." if any(k.startswith("vision_model.") for k in vision.state_dict()) else ""


def clip_naming(file: TensorFile) -> str:
    """``"wan"``, ``"open_clip"`` (``visual.transformer.resblocks``) or ``"transformers"``, from the keys."""
    keys = file.keys()
    if not any(k.startswith(TOWER) for k in keys):
        return "transformers"
    return "open_clip" if any(k.startswith(TOWER + "transformer.resblocks.") for k in keys) else "wan"


def _same(tensor: Tensor) -> Tensor:
    return tensor


def _split(index: int):
    return lambda tensor: tensor.chunk(3, dim=0)[index]


def _tower_entries(layout: Layout, file: TensorFile, key: str, shape: tuple[int, ...]):
    """transformers entries (relative to the tower) of ``key`` below ``visual.``; None when it maps to none."""
    rest = key[len(TOWER):]
    if rest == layout.class_embedding:
        return [(CLASS, shape[-1:], lambda t: t.reshape(t.shape[-1]))]
    if rest == layout.position_embedding:
        return [(POSITION, shape[-2:], lambda t: t.reshape(t.shape[-2:]))]
    match = layout.pattern.match(rest)
    if match:
        index, leaf = match.groups()
        if leaf in layout.fused:
            if not shape or shape[0] % 3:
                raise UserError(f"{file.where(key)}: '{key}' has shape {list(shape)}, not q, k and v stacked")
            part = (shape[0] // 3, *shape[1:])
            return [(f"encoder.layers.{index}.self_attn.{name}.{layout.fused[leaf]}", part, _split(i))
                    for i, name in enumerate(PROJECTIONS)]
        inner = rename_path(leaf, layout.inner)
        return None if inner is None else [(f"encoder.layers.{index}.{inner}", shape, _same)]
    top = rename_path(rest, layout.top)
    return None if top is None else [(top, shape, _same)]


def clip_view(file: TensorFile, prefix: str = "") -> tuple[DerivedFile, str, dict[str, int]]:
    """``file``'s image tower in ``CLIPVisionModel``'s naming under ``prefix``; its naming; what goes unused.

    A key inside the tower that the table does not know keeps its own name, so the load reports it
    as unexpected rather than passing over it.
    """
    naming = clip_naming(file)
    unused: dict[str, int] = {}

    def skip(label: str) -> list:
        unused[label] = unused.get(label, 0) + 1
        return []

    def derive(key: str, shape: tuple[int, ...]):
        if naming == "transformers":
            rest = key.removeprefix("vision_model.")
            head = rest.split(".", 1)[0]
            return skip(head) if head in _HF_UNUSED else [(prefix + rest, shape, _same)]
        layout = LAYOUTS[naming]
        if not key.startswith(TOWER):
            return skip(key.split(".", 1)[0])
        if key[len(TOWER):].split(".", 1)[0] == layout.projection:
            return skip(TOWER + layout.projection)
        entries = _tower_entries(layout, file, key, shape)
        return [(key, shape, _same)] if entries is None else [(prefix + k, s, fn) for k, s, fn in entries]

    view = DerivedFile(file, derive)
    return view, naming, unused


def clip_state_dict(vision: nn.Module, naming: str = "wan") -> dict[str, Tensor]:
    """The tower's tensors as a ``naming`` ("wan" or "open_clip") checkpoint holds them below ``visual.``.

    The inverse of the load's table: q, k, v stacked into the fused projection, the class and
    position embeddings given the stored shape. The text tower and the projection are not written.
    """
    if naming not in LAYOUTS:
        raise UserError(f"naming must be one of {list(LAYOUTS)}, got {naming!r}")
    layout = LAYOUTS[naming]
    top, inner = ({v: k for k, v in table.items()} for table in (layout.top, layout.inner))
    fused = {part: leaf for leaf, part in layout.fused.items()}
    prefix = module_prefix(vision)
    state = {k[len(prefix):]: v for k, v in vision.state_dict().items()}
    out: dict[str, Tensor] = {}
    for key, value in state.items():
        match = _HF_LAYER.match(key)
        if key == CLASS:
            out[TOWER + layout.class_embedding] = value.reshape(1, 1, -1) if layout.batched else value
        elif key == POSITION:
            out[TOWER + layout.position_embedding] = value[None] if layout.batched else value
        elif match is None:
            out[TOWER + (rename_path(key, top) or key)] = value
        else:
            index, leaf = match.groups()
            block = TOWER + layout.block.format(index)
            module, _, part = leaf.rpartition(".")
            if module.removeprefix("self_attn.") not in PROJECTIONS:
                out[block + (rename_path(leaf, inner) or leaf)] = value
            elif module == "self_attn.q_proj":  # k and v join it
                rows = [state[f"encoder.layers.{index}.self_attn.{p}.{part}"] for p in PROJECTIONS]
                out[block + fused[part]] = torch.cat(rows)
    return out


def load_clip(vision: nn.Module, path: str | Path, random_prefixes: tuple[str, ...] = (),
              strict: bool = True) -> LoadReport:
    """Load the image tower of a Wan-, open_clip- or transformers-named CLIP checkpoint into ``vision``.

    ``vision`` is a ``CLIPVisionModel`` (:func:`clip_vision`). Tower keys the file leaves unfilled
    refuse the load unless under ``random_prefixes``; on a meta-device ``vision`` only the report is made.
    """
    view, naming, unused = clip_view(open_tensors(pipeline_subfolder(path, "image_encoder")), module_prefix(vision))
    return load_mapped(vision, view, _same, component="image_encoder", naming=naming,
                       random_prefixes=random_prefixes, strict=strict, ignored=unused)


def clip_vision(overrides: dict | None = None, device: str | torch.device | None = None,
                dtype: torch.dtype | None = None) -> nn.Module:
    """transformers' ``CLIPVisionModel`` at ViT-H/14's size (``overrides`` change ``VIT_H_14``'s fields), frozen.

    Callers get the module without naming transformers; on ``device="meta"`` it costs no memory.
    """
    transformers = require_transformers()
    config = transformers.CLIPVisionConfig(**{**VIT_H_14, **(overrides or {})})
    with building(device, dtype):
        vision = transformers.CLIPVisionModel(config)
    return vision.eval().requires_grad_(False)


def image_tokens(vision: nn.Module, images: Tensor) -> Tensor:
    """CLIP tokens [B, 1 + (size / patch)^2, width] of images [B, 3, H, W] in [-1, 1], as Wan2.1-I2V takes them.

    Wan resizes bicubically to the tower's input size, maps [-1, 1] to [0, 1], normalises with
    CLIP's mean and std, and keeps the output of every block but the last (transformers' hidden
    state -2), without the final norm: [B, 257, 1280] for ViT-H/14 at 224 x 224.
    """
    if images.ndim != 4 or images.shape[1] != 3:
        raise UserError(f"images must be [B, 3, H, W], got {list(images.shape)}")
    weight = next(vision.parameters())
    size = (vision.config.image_size,) * 2
    x = F.interpolate(images.to(weight), size=size, mode="bicubic", align_corners=False)
    mean, std = (torch.tensor(v, dtype=weight.dtype, device=weight.device)[:, None, None] for v in (MEAN, STD))
    with torch.no_grad():
        out = vision(pixel_values=(x * 0.5 + 0.5 - mean) / std, output_hidden_states=True)
    return out.hidden_states[-2]
