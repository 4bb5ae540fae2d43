"""umT5-XXL text-encoder weights (Wan's ``models_t5_umt5-xxl-enc-bf16.pth``) into transformers' ``UMT5EncoderModel``.

At paper scale (``model.context.kind = "umt5-clip"``) an instruction enters the DiT as the
[B, 512, 4096] output of umT5-XXL's encoder, frozen. Wan2.2 ships that encoder under the module
names of its own ``wan/modules/t5.py``; the network is not copied here -- transformers' module is
the implementation, and the table below renames Wan's keys onto it. Like umT5 itself, Wan's encoder
gives every block its own relative-position bias (``shared_pos=False``), so ``blocks.i.pos_embedding``
is block i's bias and there is no shared one.

Wan -> transformers (``blocks.i`` -> ``encoder.block.i``):

- ``token_embedding`` -> ``shared``, and ``encoder.embed_tokens`` (the same tensor, tied)
- ``blocks.i.norm1``, ``attn.q/k/v/o``, ``pos_embedding.embedding`` -> ``layer.0.layer_norm``,
  ``layer.0.SelfAttention.q/k/v/o``, ``layer.0.SelfAttention.relative_attention_bias``
- ``blocks.i.norm2``, ``ffn.gate.0``, ``ffn.fc1``, ``ffn.fc2`` -> ``layer.1.layer_norm``,
  ``layer.1.DenseReluDense.wi_0``, ``wi_1``, ``wo``
- ``norm`` -> ``encoder.final_layer_norm``

The GELU sits on the gate in both (Wan: ``fc1(x) * gelu(gate(x))``; transformers:
``gelu(wi_0(x)) * wi_1(x)``), which is why the gate is ``wi_0``. A transformers-named folder (a
diffusers pipeline's ``text_encoder/``) loads by the identity. Neither scales attention logits.
"""

from __future__ import annotations

import html
import re
from collections.abc import Sequence
from pathlib import Path

import torch
from torch import Tensor, nn

from ..errors import UserError
from .files import DerivedFile, TensorFile, open_tensors, pipeline_subfolder
from .hf import building, require_transformers
from .load import LoadReport, load_mapped, rename_path

# google/umt5-xxl's encoder as Wan2.2's umt5_xxl() builds it (wan/modules/t5.py), in UMT5Config's terms
UMT5_XXL = {"vocab_size": 256384, "d_model": 4096, "d_kv": 64, "d_ff": 10240, "num_layers": 24, "num_heads": 64,
            "relative_attention_num_buckets": 32, "relative_attention_max_distance": 128,
            "feed_forward_proj": "gated-gelu", "layer_norm_epsilon": 1e-6}
TEXT_LEN = 512  # Wan's text_len: tokens per instruction, padded or truncated

TOP = {"token_embedding": "shared", "norm": "encoder.final_layer_norm"}
BLOCK = {
    "norm1": "layer.0.layer_norm",
    "attn.q": "layer.0.SelfAttention.q",
    "attn.k": "layer.0.SelfAttention.k",
    "attn.v": "layer.0.SelfAttention.v",
    "attn.o": "layer.0.SelfAttention.o",
    "pos_embedding.embedding": "layer.0.SelfAttention.relative_attention_bias",
    "norm2": "layer.1.layer_norm",
    "ffn.gate.0": "layer.1.DenseReluDense.wi_0",
    "ffn.fc1": "layer.1.DenseReluDense.wi_1",
    "ffn.fc2": "layer.1.DenseReluDense.wo",
}
TIED = ("shared.weight", "encoder.embed_tokens.weight")  # one embedding, two state-dict entries

_WAN_BLOCK = re.compile(r"^blocks\.(\d+)\.(.+)$")
_HF_BLOCK = re.compile(r"^encoder\.block\.(\d+)\.(.+)$")
_TOP_INVERSE = {v: k for k, v in TOP.items()}
_BLOCK_INVERSE = {v: k for k, v in BLOCK.items()}


def wan_to_transformers(key: str) -> str:
    """A Wan-named umT5 encoder key in ``UMT5EncoderModel``'s naming (unknown keys unchanged)."""
    match = _WAN_BLOCK.match(key)
    if match:
        inner = rename_path(match.group(2), BLOCK)
        return key if inner is None else f"encoder.block.{match.group(1)}.{inner}"
    return rename_path(key, TOP) or key


def transformers_to_wan(key: str) -> str | None:
    """The Wan name of a ``UMT5EncoderModel`` key; None for ``encoder.embed_tokens``, which Wan stores once."""
    if key == TIED[1]:
        return None
    match = _HF_BLOCK.match(key)
    if match:
        inner = rename_path(match.group(2), _BLOCK_INVERSE)
        return key if inner is None else f"blocks.{match.group(1)}.{inner}"
    return rename_path(key, _TOP_INVERSE) or key


def umt5_state_dict(encoder: nn.Module) -> dict[str, Tensor]:
    """The encoder's tensors as Wan's ``models_t5_umt5-xxl-enc-bf16.pth`` holds them (the table's inverse)."""
    return {name: v for k, v in encoder.state_dict().items() if (name := transformers_to_wan(k)) is not None}


def umt5_naming(file: TensorFile) -> str:
    """``"wan"`` for Wan's names (``blocks.*``, ``token_embedding``), else ``"transformers"``."""
    return "wan" if any(k.startswith(("blocks.", "token_embedding.")) for k in file.keys()) else "transformers"


def _same(tensor: Tensor) -> Tensor:
    return tensor


def umt5_view(file: TensorFile) -> tuple[DerivedFile, str]:
    """``file`` in ``UMT5EncoderModel``'s naming, the one stored embedding filling both tied entries; its naming."""
    naming = umt5_naming(file)
    rename = wan_to_transformers if naming == "wan" else _same
    has_shared = any(rename(k) == TIED[0] for k in file.keys())

    def derive(key: str, shape: tuple[int, ...]):
        new = rename(key)
        if new not in TIED:
            return [(new, shape, _same)]
        if new == TIED[1] and has_shared:  # a file holding both keeps the first; they are one tensor
            return []
        return [(name, shape, _same) for name in TIED]

    return DerivedFile(file, derive), naming


def load_umt5(encoder: nn.Module, path: str | Path, random_prefixes: tuple[str, ...] = (),
              strict: bool = True) -> LoadReport:
    """Load a Wan- or transformers-named umT5 encoder checkpoint into ``encoder`` (a ``UMT5EncoderModel``).

    Any module key the file leaves unfilled refuses the load unless it lies under ``random_prefixes``
    (see ``weights.load``); on a meta-device ``encoder`` only the report is made.
    """
    view, naming = umt5_view(open_tensors(pipeline_subfolder(path, "text_encoder")))
    return load_mapped(encoder, view, _same, component="text_encoder", naming=naming,
                       random_prefixes=random_prefixes, strict=strict)


def umt5_encoder(overrides: dict | None = None, device: str | torch.device | None = None,
                 dtype: torch.dtype | None = None) -> nn.Module:
    """transformers' ``UMT5EncoderModel`` at umT5-XXL's size (``overrides`` change ``UMT5_XXL``'s fields), frozen.

    Callers get the module without naming transformers; on ``device="meta"`` it costs no memory.
    """
    transformers = require_transformers()
    config = transformers.UMT5Config(**{**UMT5_XXL, **(overrides or {})})
    with building(device, dtype):
        encoder = transformers.UMT5EncoderModel(config)
    return encoder.eval().requires_grad_(False)


def load_tokenizer(folder: str | Path):
    """The umT5 tokenizer from a local folder (Wan ships it as ``google/umt5-xxl``); nothing is downloaded."""
    folder = Path(folder)
    if not folder.is_dir():
        raise UserError(f"{folder}: tokenizer folder not found")
    transformers = require_transformers()
    try:
        return transformers.AutoTokenizer.from_pretrained(str(folder), local_files_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to read the folder is a bad folder for the user
        raise UserError(f"{folder}: not a readable tokenizer folder ({' '.join(str(exc).split())})") from None


def clean_text(text: str) -> str:
    """Wan's "whitespace" cleaning: HTML entities undone (twice, as Wan does) and runs of whitespace collapsed.

    Wan also passes text through ftfy's mojibake repair first; that dependency is not taken here,
    so only text with broken encodings can tokenize differently.
    """
    return " ".join(html.unescape(html.unescape(text)).split())


def encode_text(encoder: nn.Module, tokenizer, texts: str | Sequence[str],
                length: int = TEXT_LEN) -> tuple[Tensor, Tensor]:
    """Instruction embeddings [B, length, d_model] and mask [B, length] (True on real tokens), as Wan feeds its DiT.

    Wan keeps each instruction's real tokens and zero-pads them back to ``text_len``, so padded
    positions are zero here too; the mask lets cross-attention skip them.
    """
    texts = [texts] if isinstance(texts, str) else list(texts)
    batch = tokenizer([clean_text(t) for t in texts], padding="max_length", truncation=True, max_length=length,
                      add_special_tokens=True, return_tensors="pt")
    device = next(encoder.parameters()).device
    ids, mask = batch["input_ids"].to(device), batch["attention_mask"].to(device)
    with torch.no_grad():
        hidden = encoder(input_ids=ids, attention_mask=mask).last_hidden_state
    mask = mask.bool()
    return hidden * mask[..., None].to(hidden.dtype), mask
