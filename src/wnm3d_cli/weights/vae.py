"""Wan2.2 VAE weights into :class:`~wnm3d_cli.models.vae.CausalVideoVAE`.

The project VAE is named as diffusers' ``AutoencoderKLWan`` (``models/vae.py``), so a diffusers
folder (``Wan-AI/Wan2.2-TI2V-5B-Diffusers``, its ``vae/``) maps by the identity. Wan's own
``Wan2.2_VAE.pth`` keeps the names of ``wan/modules/vae2_2.py``, whose modules are
``nn.Sequential`` lists; :func:`wan_to_project` renames them by structure.

Wan2.2 (``Wan2.2_VAE.pth``) -> project / diffusers:

- ``conv1``, ``conv2`` -> ``quant_conv``, ``post_quant_conv``
- ``encoder.conv1``, ``decoder.conv1`` -> ``encoder.conv_in``, ``decoder.conv_in``
- ``*.middle.0`` / ``.1`` / ``.2`` -> ``*.mid_block.resnets.0`` / ``attentions.0`` / ``resnets.1``
- ``*.head.0``, ``*.head.2`` -> ``*.norm_out``, ``*.conv_out``
- ``encoder.downsamples.i.downsamples.j`` -> ``encoder.down_blocks.i.resnets.j`` (a residual block) or
  ``encoder.down_blocks.i.downsampler`` (the Resample after them: ``resample.1``, ``time_conv``)
- ``decoder.upsamples.i.upsamples.j`` -> ``decoder.up_blocks.i.resnets.j`` or ``decoder.up_blocks.i.upsampler``
- inside a residual block ``residual.0`` / ``.2`` / ``.3`` / ``.6``, ``shortcut`` -> ``norm1`` / ``conv1`` /
  ``norm2`` / ``conv2``, ``conv_shortcut``

Neither checkpoint holds the latent normalisation the model's ``latent_mean`` / ``latent_std``
buffers carry: a diffusers folder has it in ``config.json`` (``latents_mean``, ``latents_std``),
and for the ``.pth`` the 48 values ship with this package (``wan22_vae_latents.json``, sources
named in it), read by :func:`wan22_latent_stats`.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import torch
from torch import nn

from ..errors import UserError
from .files import TensorFile, open_tensors, pipeline_subfolder
from .load import LoadReport, load_mapped

LATENTS_FILE = Path(__file__).with_name("wan22_vae_latents.json")
STAT_KEYS = ("latent_mean", "latent_std")

_FIXED = {
    "conv1": "quant_conv",
    "conv2": "post_quant_conv",
    "encoder.conv1": "encoder.conv_in",
    "decoder.conv1": "decoder.conv_in",
    "encoder.head.0": "encoder.norm_out",
    "encoder.head.2": "encoder.conv_out",
    "decoder.head.0": "decoder.norm_out",
    "decoder.head.2": "decoder.conv_out",
}
_MIDDLE = {"0": "resnets.0", "1": "attentions.0", "2": "resnets.1"}
_RESIDUAL = {"residual.0": "norm1", "residual.2": "conv1", "residual.3": "norm2", "residual.6": "conv2",
             "shortcut": "conv_shortcut"}
_STAGE = re.compile(r"^(encoder\.downsamples|decoder\.upsamples)\.(\d+)\.(?:downsamples|upsamples)\.(\d+)\.(.+)$")
_MID = re.compile(r"^(encoder|decoder)\.middle\.(\d)\.(.+)$")


def _residual(rest: str) -> str | None:
    for src, dst in _RESIDUAL.items():
        if rest.startswith(src + "."):
            return dst + rest[len(src):]
    return None


def wan_to_project(key: str) -> str:
    """A ``Wan2.2_VAE.pth`` key in the project's (= diffusers') naming; unknown keys come back unchanged."""
    module, _, leaf = key.rpartition(".")
    if module in _FIXED:
        return f"{_FIXED[module]}.{leaf}"
    match = _MID.match(key)
    if match and match.group(2) in _MIDDLE:
        side, index, rest = match.groups()
        inner = _residual(rest) if index != "1" else rest
        return key if inner is None else f"{side}.mid_block.{_MIDDLE[index]}.{inner}"
    match = _STAGE.match(key)
    if match:
        stage, i, j, rest = match.groups()
        side, blocks, sampler = (("encoder", "down_blocks", "downsampler") if stage.startswith("encoder")
                                 else ("decoder", "up_blocks", "upsampler"))
        if rest.startswith(("resample.", "time_conv.")):
            return f"{side}.{blocks}.{i}.{sampler}.{rest}"
        inner = _residual(rest)
        if inner is not None:
            return f"{side}.{blocks}.{i}.resnets.{j}.{inner}"
    return key


def vae_naming(file: TensorFile) -> str:
    """``"wan"`` for ``Wan2.2_VAE.pth`` names (``encoder.conv1``, ``downsamples``), else ``"diffusers"``."""
    if any(k.startswith(("encoder.conv1.", "encoder.downsamples.", "encoder.middle.")) for k in file.keys()):
        return "wan"
    return "diffusers"


def wan22_latent_stats() -> tuple[torch.Tensor, torch.Tensor]:
    """The Wan2.2 VAE's 48 per-channel latent means and standard deviations (float32), package data."""
    doc = json.loads(LATENTS_FILE.read_text())
    return torch.tensor(doc["mean"], dtype=torch.float32), torch.tensor(doc["std"], dtype=torch.float32)


def _config_stats(weights: Path) -> tuple[torch.Tensor, torch.Tensor] | None:
    """``latents_mean`` / ``latents_std`` from a diffusers ``config.json`` beside the weights, if any."""
    folder = weights if weights.is_dir() else weights.parent
    config = folder / "config.json"
    if not config.is_file():
        return None
    try:
        doc = json.loads(config.read_text())
    except (OSError, ValueError) as exc:
        raise UserError(f"{config}: not readable JSON ({' '.join(str(exc).split())})") from None
    mean, std = doc.get("latents_mean"), doc.get("latents_std")
    if mean is None or std is None:
        return None
    return torch.tensor(mean, dtype=torch.float32), torch.tensor(std, dtype=torch.float32)


def load_vae(vae: nn.Module, path: str | Path, random_prefixes: tuple[str, ...] = (),
             latent_stats: tuple[torch.Tensor, torch.Tensor] | None = None, strict: bool = True) -> LoadReport:
    """Load a Wan2.2 VAE (``Wan2.2_VAE.pth`` or a diffusers folder) into ``vae`` (a CausalVideoVAE).

    The latent statistics come from the file when it holds them (a project checkpoint), else from
    ``latent_stats``, else from a diffusers ``config.json`` beside the weights, else (Wan naming)
    from the package's Wan2.2 values; a length other than the model's latent channels is a mismatch.
    """
    path = pipeline_subfolder(path, "vae")
    file = open_tensors(path)
    naming = vae_naming(file)
    stats, source = latent_stats, "the caller"
    if stats is None:
        stats, source = _config_stats(path), "config.json"
    if stats is None and naming == "wan":
        stats, source = wan22_latent_stats(), LATENTS_FILE.name
    extra = {} if stats is None else dict(zip(STAT_KEYS, stats))
    rename = wan_to_project if naming == "wan" else (lambda k: k)
    return load_mapped(vae, file, rename, component="vae", naming=naming, random_prefixes=random_prefixes,
                       extra=extra, extra_source=source, strict=strict)
