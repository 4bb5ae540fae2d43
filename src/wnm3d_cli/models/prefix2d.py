"""WNM-2D history prefix: the backbone's native VAE-encoded RGB-history pathway (paper App. A.1).

The K history frames are VAE-encoded (33 frames -> 9 latent frames of 10x20 at the paper recipe)
and patchified by a Wan-style ``patch_embedding`` (Conv3d, kernel = stride = patch) into
T' * (h/2) * (w/2) tokens of DiT width: 9x5x10 = 450, the same prefix length as the 3D adapter's
lattice, in the same (t, row, col) row-major order. So the two variants differ only in what the
prefix tokens encode, never in their count or layout.
"""

from __future__ import annotations

from collections.abc import Sequence

from torch import Tensor, nn

from ..errors import UserError
from .adapter import cell_centres, fourier_dim, fourier_features

__all__ = ["RgbHistoryPrefix"]


class RgbHistoryPrefix(nn.Module):
    """History latents [B, C, T', h, w] -> prefix tokens [B, T'*(h/ph)*(w/pw), out_dim].

    ``patch_embedding`` may be passed in to share the DiT's own patch embedding (the literal
    "native" pathway: history latents patchified by the same weights as the denoised video);
    otherwise the prefix owns a Conv3d of the same shape, which a Wan2.2 checkpoint can fill.

    ``pos_embed`` is a Linear on a Fourier code of each token's unit-cube (t, row, col) cell
    centre (the convention of the 3D adapter's target-coordinate embedding, so both prefixes mark
    position alike). It is zero-initialised so that at step 0 the prefix is exactly the native
    patch embedding; it learns a position code only if the DiT's attention needs one.
    """

    def __init__(self, latent_channels: int, patch: Sequence[int], out_dim: int, *,
                 fourier_bands: int = 8, patch_embedding: nn.Conv3d | None = None):
        super().__init__()
        patch = tuple(int(p) for p in patch)
        if latent_channels <= 0 or out_dim <= 0:
            raise UserError(f"2d prefix needs positive widths, got latent_channels={latent_channels}, out_dim={out_dim}")
        if len(patch) != 3 or any(p <= 0 for p in patch):
            raise UserError(f"2d prefix patch must be three positive sizes, got {list(patch)}")
        if patch_embedding is None:
            patch_embedding = nn.Conv3d(latent_channels, out_dim, kernel_size=patch, stride=patch)
        elif (patch_embedding.in_channels != latent_channels or patch_embedding.out_channels != out_dim
              or tuple(patch_embedding.kernel_size) != patch or tuple(patch_embedding.stride) != patch):
            raise UserError("shared patch embedding does not match the 2d prefix's channels and patch")
        self.latent_channels = latent_channels
        self.patch = patch
        self.out_dim = out_dim
        self.fourier_bands = fourier_bands
        self.patch_embedding = patch_embedding
        self.pos_embed = nn.Linear(fourier_dim(fourier_bands), out_dim)
        nn.init.zeros_(self.pos_embed.weight)
        nn.init.zeros_(self.pos_embed.bias)

    def token_grid(self, latent_shape: Sequence[int]) -> tuple[int, int, int]:
        """(T'/pt, h/ph, w/pw) for latents of shape (T', h, w); the prefix length is its product."""
        t, h, w = (int(s) for s in latent_shape)
        if any(s % p for s, p in zip((t, h, w), self.patch)):
            raise UserError(
                f"history latent grid {t}x{h}x{w} is not divisible by the patch {'x'.join(map(str, self.patch))}; "
                "choose sim.height/width so that the latent grid is"
            )
        return t // self.patch[0], h // self.patch[1], w // self.patch[2]

    def forward(self, latents: Tensor) -> Tensor:
        if latents.dim() != 5 or latents.shape[1] != self.latent_channels:
            raise ValueError(f"2d prefix expects latents [B, {self.latent_channels}, T', h, w], got {list(latents.shape)}")
        grid = self.token_grid(latents.shape[2:])
        tokens = self.patch_embedding(latents).flatten(2).transpose(1, 2)  # (t, row, col) row-major
        w = self.pos_embed.weight
        centres = cell_centres(grid).to(device=w.device, dtype=w.dtype)
        return tokens + self.pos_embed(fourier_features(centres, self.fourier_bands))
