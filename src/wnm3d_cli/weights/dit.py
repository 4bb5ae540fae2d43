"""Wan2.2-TI2V-5B transformer weights into :class:`~wnm3d_cli.models.dit.WorldActionDiT`.

The project DiT is named as Wan names its model (``models/dit.py``), so a checkpoint in Wan's
naming -- the ``diffusion_pytorch_model-0000N-of-0000M.safetensors`` shards and their index in
``Wan-AI/Wan2.2-TI2V-5B`` -- maps by the identity. A diffusers-format folder
(``Wan-AI/Wan2.2-TI2V-5B-Diffusers``, its ``transformer/``) uses diffusers' names; the tables below
are the inverse of the renaming diffusers applies when it converts a Wan checkpoint
(``convert_wan_transformer_to_diffusers``), written as module paths so that the mapping is exact
on path segments rather than on substrings. A DreamZero checkpoint (``model.safetensors`` and its
index, the whole policy) holds the DiT under ``action_head.model.`` in Wan's names, its action heads
included (``model.dit.action_layout = "dreamzero"``); what else it holds -- the policy's text and
image encoders and VAE, the DiT's proprioceptive-state pathway, which this project has no input
for -- is listed as not used. The naming of a file is read from its keys.

What a Wan checkpoint does not hold (``action_encoder``, ``action_decoder``; for the TI2V model the
CLIP branch, which it lacks: ``img_emb`` and, with separate image attention, each block's ``k_img``,
``v_img``, ``norm_k_img``) keeps the model's initialisation when the recipe's
``weights.random_prefixes`` name it, and is listed in the report. The prefix ``img_emb`` stands for
the whole CLIP branch, since a checkpoint holds all of it or none (Wan2.1-I2V and DreamZero all of
it); the report counts the block parts as ``blocks.*.cross_attn.k_img`` and so on.
"""

from __future__ import annotations

import re
from pathlib import Path

import torch
from torch import nn

from ..errors import UserError
from ..models.dit import IMAGE_ATTENTION, wan22_state_keys
from .files import DerivedFile, TensorFile, open_tensors, pipeline_subfolder, write_sharded
from .load import LoadReport, load_mapped, under

NAMINGS = ("wan", "diffusers", "dreamzero")
DREAMZERO_PREFIX = "action_head.model."  # where a DreamZero policy checkpoint keeps its DiT
DREAMZERO_UNUSED = ("state_encoder", "state_cond_proj")  # its proprioceptive-state pathway

# Wan module path -> diffusers module path, outside the blocks
TOP_LEVEL = {
    "text_embedding.0": "condition_embedder.text_embedder.linear_1",
    "text_embedding.2": "condition_embedder.text_embedder.linear_2",
    "time_embedding.0": "condition_embedder.time_embedder.linear_1",
    "time_embedding.2": "condition_embedder.time_embedder.linear_2",
    "time_projection.1": "condition_embedder.time_proj",
    "head.head": "proj_out",
    "head.modulation": "scale_shift_table",
    "img_emb.proj.0": "condition_embedder.image_embedder.norm1",
    "img_emb.proj.1": "condition_embedder.image_embedder.ff.net.0.proj",
    "img_emb.proj.3": "condition_embedder.image_embedder.ff.net.2",
    "img_emb.proj.4": "condition_embedder.image_embedder.norm2",
    "img_emb.emb_pos": "condition_embedder.image_embedder.pos_embed",
    "patch_embedding": "patch_embedding",
}

# Wan module path -> diffusers module path, inside ``blocks.{i}.``. Wan's norm1/norm2 carry no
# parameters; its affine cross-attention norm ``norm3`` is diffusers' ``norm2``.
BLOCK = {
    "self_attn.q": "attn1.to_q",
    "self_attn.k": "attn1.to_k",
    "self_attn.v": "attn1.to_v",
    "self_attn.o": "attn1.to_out.0",
    "self_attn.norm_q": "attn1.norm_q",
    "self_attn.norm_k": "attn1.norm_k",
    "cross_attn.q": "attn2.to_q",
    "cross_attn.k": "attn2.to_k",
    "cross_attn.v": "attn2.to_v",
    "cross_attn.o": "attn2.to_out.0",
    "cross_attn.norm_q": "attn2.norm_q",
    "cross_attn.norm_k": "attn2.norm_k",
    "cross_attn.k_img": "attn2.add_k_proj",
    "cross_attn.v_img": "attn2.add_v_proj",
    "cross_attn.norm_k_img": "attn2.norm_added_k",
    "norm3": "norm2",
    "ffn.0": "ffn.net.0.proj",
    "ffn.2": "ffn.net.2",
    "modulation": "scale_shift_table",
}

_BLOCK_KEY = re.compile(r"^(blocks\.\d+)\.(.+)$")


def _rename(key: str, table: dict[str, str]) -> str | None:
    """``key`` with its longest matching module path replaced by the table's; None when none matches."""
    best = max((src for src in table if under(key, src)), key=len, default=None)
    return None if best is None else table[best] + key[len(best):]


def _rename_key(key: str, top: dict[str, str], block: dict[str, str]) -> str:
    match = _BLOCK_KEY.match(key)
    if match:
        inner = _rename(match.group(2), block)
        return key if inner is None else f"{match.group(1)}.{inner}"
    renamed = _rename(key, top)
    return key if renamed is None else renamed


_TOP_INVERSE = {v: k for k, v in TOP_LEVEL.items()}
_BLOCK_INVERSE = {v: k for k, v in BLOCK.items()}


def wan_to_diffusers(key: str) -> str:
    """A Wan-named DiT key in diffusers' ``WanTransformer3DModel`` naming (unknown keys unchanged)."""
    return _rename_key(key, TOP_LEVEL, BLOCK)


def diffusers_to_wan(key: str) -> str:
    """A diffusers ``WanTransformer3DModel`` key in Wan's (and the project's) naming (unknown keys unchanged)."""
    return _rename_key(key, _TOP_INVERSE, _BLOCK_INVERSE)


def dit_naming(file: TensorFile) -> str:
    """``"dreamzero"`` (keys under ``action_head.model.``), ``"diffusers"`` (``condition_embedder.*``,
    ``attn1``), else ``"wan"``."""
    keys = file.keys()
    if any(k.startswith(DREAMZERO_PREFIX) for k in keys):
        return "dreamzero"
    if any(k.startswith("condition_embedder.") or ".attn1." in k or k == "proj_out.weight" for k in keys):
        return "diffusers"
    return "wan"


def _dreamzero_view(file: TensorFile) -> tuple[TensorFile, dict[str, int]]:
    """The DiT inside a DreamZero checkpoint in Wan's names, and the counts of what it is not used for."""
    ignored: dict[str, int] = {}

    def derive(key: str, shape: tuple[int, ...]):
        inner = key[len(DREAMZERO_PREFIX):] if key.startswith(DREAMZERO_PREFIX) else None
        if inner is not None and inner.split(".", 1)[0] not in DREAMZERO_UNUSED:
            return [(inner, shape, lambda t: t)]
        depth = 3 if inner is not None else 2  # action_head.model.state_encoder, action_head.vae, ...
        group = ".".join(key.split(".")[:depth])
        ignored[group] = ignored.get(group, 0) + 1
        return []

    return DerivedFile(file, derive), ignored


def load_dit(dit: nn.Module, path: str | Path, random_prefixes: tuple[str, ...] = (),
             strict: bool = True) -> LoadReport:
    """Load a Wan-, diffusers- or DreamZero-named transformer checkpoint into ``dit`` (a WorldActionDiT).

    ``random_prefixes`` are DiT state-dict prefixes (``action_encoder``) allowed to keep their
    initialisation (``img_emb``: the whole CLIP branch, module docstring); any other key the file
    does not fill refuses the load (see ``weights.load``). On a meta-device ``dit`` only the report
    is made.
    """
    file = open_tensors(pipeline_subfolder(path, "transformer"))
    naming = dit_naming(file)
    ignored: dict[str, int] = {}
    if naming == "dreamzero":
        file, ignored = _dreamzero_view(file)
    rename = diffusers_to_wan if naming == "diffusers" else (lambda k: k)
    prefixes = tuple(random_prefixes)
    if "img_emb" in prefixes:
        prefixes += tuple(f"blocks.*.{part}" for part in IMAGE_ATTENTION)
    return load_mapped(dit, file, rename, component="dit", naming=naming, random_prefixes=prefixes,
                       strict=strict, ignored=ignored)


def save_dit(dit: nn.Module, folder: str | Path, naming: str = "wan", max_shard_bytes: int = 5 * 2**30,
             prefixes: tuple[str, ...] | None = None) -> Path:
    """Write ``dit``'s weights as sharded safetensors in ``naming`` ("wan", "diffusers" or "dreamzero").

    ``prefixes`` keeps only the keys below them (default: every key, the project's own modules
    included). Returns the index path (DreamZero's checkpoints are ``model.safetensors*``).
    """
    if naming not in NAMINGS:
        raise UserError(f"naming must be one of {list(NAMINGS)}, got {naming!r}")
    state = {k: v for k, v in dit.state_dict().items()
             if prefixes is None or any(under(k, p) for p in prefixes)}
    if naming == "diffusers":
        state = {wan_to_diffusers(k): v for k, v in state.items()}
    elif naming == "dreamzero":
        state = {DREAMZERO_PREFIX + k: v for k, v in state.items()}
    name = "model" if naming == "dreamzero" else "diffusion_pytorch_model"
    return write_sharded({k: v.detach().cpu() for k, v in state.items()}, folder, name, max_shard_bytes)


def wan_state_dict(dit: nn.Module) -> dict[str, torch.Tensor]:
    """The DiT's state dict restricted to what a Wan2.2-TI2V-5B checkpoint holds (the Wan modules, no CLIP branch)."""
    keys = set(wan22_state_keys(dit))
    return {k: v for k, v in dit.state_dict().items() if k in keys}
