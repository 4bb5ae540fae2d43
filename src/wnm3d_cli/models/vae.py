"""Causal video VAE with the Wan2.2 structure (the backbone's native video autoencoder).

Layout, as in Wan2.2-TI2V-5B's VAE: 2x2 pixel patchify (3 -> 12 channels), a causal Conv3d encoder
of residual down-blocks (`base * channel_mult` widths, one stride-2 spatial stage per multiplier
but the last, the last log2(temporal_stride) of them also stride-2 in time), a mid block with
per-frame spatial self-attention, a mean/log-variance head (KL-regularised), and a mirrored decoder
of residual up-blocks. Module and parameter names follow diffusers' ``AutoencoderKLWan``
(``encoder.down_blocks.{i}.resnets.{j}.conv1``, ``quant_conv``, ``decoder.up_blocks...``) so that
a Wan2.2 state dict maps in by a name table rather than by rewriting modules.

Causality and the first frame. The reference encodes chunk by chunk (frame 0 alone, then 4 frames
at a time) with cached convolution state; this module computes the identical function over the
whole clip at once: every temporal convolution is zero-padded on the past side only, and each x2
temporal downsampler passes frame 0 through untouched and reduces frames (2j-2, 2j-1, 2j) to output
j >= 1. Hence 1 + 4k frames give 1 + k latents, latent 0 depends on frame 0 only and latent j on
frames <= 4j. The decoder mirrors this: latent 0 yields frame 0, latent j yields frames 4j-3..4j,
and no output frame depends on a later latent.

Latents handed to the rest of the model are normalised per channel with the `latent_mean` /
`latent_std` buffers (identity until `train.pretrain.fit_latent_stats` sets them after pretraining;
a Wan2.2 checkpoint ships its own values).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from ..errors import UserError
from ..recipe import VaeConfig
from .layers import CausalConv3d, ChannelRMSNorm

PATCH = 2  # Wan2.2 patchifies 2x2 pixels into channels before the encoder
LOGVAR_RANGE = (-30.0, 20.0)  # clamp of the posterior log-variance, as the reference distribution does


def patchify(x: torch.Tensor, p: int = PATCH) -> torch.Tensor:
    """[B, C, T, H, W] -> [B, C*p*p, T, H/p, W/p], channel order (c, col offset, row offset) like Wan2.2."""
    b, c, t, h, w = x.shape
    x = x.view(b, c, t, h // p, p, w // p, p)
    return x.permute(0, 1, 6, 4, 2, 3, 5).reshape(b, c * p * p, t, h // p, w // p)


def unpatchify(x: torch.Tensor, p: int = PATCH) -> torch.Tensor:
    """Inverse of :func:`patchify`."""
    b, cp, t, h, w = x.shape
    c = cp // (p * p)
    x = x.view(b, c, p, p, t, h, w)
    return x.permute(0, 1, 4, 5, 3, 6, 2).reshape(b, c, t, h * p, w * p)


def _per_frame(module: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """Apply a 2-D module to every frame of [B, C, T, H, W]."""
    b, c, t, h, w = x.shape
    y = module(x.transpose(1, 2).reshape(b * t, c, h, w))
    return y.view(b, t, *y.shape[1:]).transpose(1, 2)


class AvgDown3D(nn.Module):
    """Parameter-free shortcut of a down block: space/time-to-channel then group averaging.

    Time is zero-padded at the front to a multiple of the factor, so frame 0 forms its own group
    (with padding) and the shortcut stays causal exactly like the main path.
    """

    def __init__(self, in_channels: int, out_channels: int, factor_t: int, factor_s: int = 1) -> None:
        super().__init__()
        factor = factor_t * factor_s * factor_s
        if (in_channels * factor) % out_channels:
            raise ValueError(f"AvgDown3D: {in_channels}*{factor} is not a multiple of {out_channels}")
        self.out_channels, self.factor_t, self.factor_s = out_channels, factor_t, factor_s
        self.group = in_channels * factor // out_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ft, fs = self.factor_t, self.factor_s
        x = F.pad(x, (0, 0, 0, 0, (ft - x.shape[2] % ft) % ft, 0))
        b, c, t, h, w = x.shape
        x = x.view(b, c, t // ft, ft, h // fs, fs, w // fs, fs).permute(0, 1, 3, 5, 7, 2, 4, 6)
        x = x.reshape(b, self.out_channels, self.group, t // ft, h // fs, w // fs)
        return x.mean(dim=2)


class DupUp3D(nn.Module):
    """Parameter-free shortcut of an up block: channel-to-space/time by duplication.

    The first latent frame expands to a single frame (its first factor_t - 1 copies are dropped),
    matching the main path's 1 + factor_t * (T - 1) frames.
    """

    def __init__(self, in_channels: int, out_channels: int, factor_t: int, factor_s: int = 1) -> None:
        super().__init__()
        factor = factor_t * factor_s * factor_s
        if (out_channels * factor) % in_channels:
            raise ValueError(f"DupUp3D: {out_channels}*{factor} is not a multiple of {in_channels}")
        self.out_channels, self.factor_t, self.factor_s = out_channels, factor_t, factor_s
        self.repeats = out_channels * factor // in_channels

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        ft, fs = self.factor_t, self.factor_s
        b, _, t, h, w = x.shape
        x = x.repeat_interleave(self.repeats, dim=1)
        x = x.view(b, self.out_channels, ft, fs, fs, t, h, w).permute(0, 1, 5, 2, 6, 3, 7, 4)
        x = x.reshape(b, self.out_channels, t * ft, h * fs, w * fs)
        return x[:, :, ft - 1 :]


class Resample(nn.Module):
    """Stride-2 spatial (and optionally causal x2 temporal) down- or up-sampling.

    Modes: ``downsample2d``, ``downsample3d``, ``upsample2d``, ``upsample3d``. The spatial part is a
    per-frame Conv2d (`resample.1`); the temporal part is `time_conv`.
    """

    def __init__(self, dim: int, mode: str, out_dim: int | None = None) -> None:
        super().__init__()
        self.mode = mode
        if mode in ("upsample2d", "upsample3d"):
            self.resample = nn.Sequential(
                nn.Upsample(scale_factor=(2.0, 2.0), mode="nearest-exact"),
                nn.Conv2d(dim, out_dim if out_dim is not None else dim // 2, 3, padding=1),
            )
            if mode == "upsample3d":
                # each latent frame t >= 1 becomes two frames: channels [0:dim] then [dim:2dim]
                self.time_conv = CausalConv3d(dim, dim * 2, (3, 1, 1), padding=(1, 0, 0))
        elif mode in ("downsample2d", "downsample3d"):
            # pad right/bottom only: with stride 2 and kernel 3 the output pixel i covers 2i..2i+2
            self.resample = nn.Sequential(nn.ZeroPad2d((0, 1, 0, 1)), nn.Conv2d(dim, dim, 3, stride=(2, 2)))
            if mode == "downsample3d":
                self.time_conv = CausalConv3d(dim, dim, (3, 1, 1), stride=(2, 1, 1), padding=(0, 0, 0))
        else:
            raise ValueError(f"unknown resample mode {mode!r}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.mode == "upsample3d" and x.shape[2] > 1:
            b, c, t, h, w = x.shape
            # frame 0 is not doubled; later frames see only latents >= 1 (the reference's first-chunk rule)
            rest = self.time_conv(x[:, :, 1:]).view(b, 2, c, t - 1, h, w)
            rest = rest.permute(0, 2, 3, 1, 4, 5).reshape(b, c, 2 * (t - 1), h, w)
            x = torch.cat([x[:, :, :1], rest], dim=2)
        x = _per_frame(self.resample, x)
        if self.mode == "downsample3d" and x.shape[2] > 1:
            # windows (0,1,2), (2,3,4), ...: output j >= 1 sees frames 2j-2..2j; frame 0 passes through
            x = torch.cat([x[:, :, :1], self.time_conv(x)], dim=2)
        return x


class ResidualBlock(nn.Module):
    """RMSNorm -> SiLU -> causal 3x3x3 conv, twice, plus a (1x1x1 projected) skip."""

    def __init__(self, in_dim: int, out_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.norm1 = ChannelRMSNorm(in_dim)
        self.conv1 = CausalConv3d(in_dim, out_dim, 3, padding=1)
        self.norm2 = ChannelRMSNorm(out_dim)
        self.dropout = nn.Dropout(dropout)
        self.conv2 = CausalConv3d(out_dim, out_dim, 3, padding=1)
        self.conv_shortcut = CausalConv3d(in_dim, out_dim, 1) if in_dim != out_dim else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.conv_shortcut(x)
        x = self.conv1(F.silu(self.norm1(x)))
        x = self.conv2(self.dropout(F.silu(self.norm2(x))))
        return x + h


class AttentionBlock(nn.Module):
    """Single-head self-attention over the pixels of each frame (no temporal mixing: stays causal)."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.norm = ChannelRMSNorm(dim, spatial_dims=2)
        self.to_qkv = nn.Conv2d(dim, dim * 3, 1)
        self.proj = nn.Conv2d(dim, dim, 1)

    def _frame(self, x: torch.Tensor) -> torch.Tensor:
        n, c, h, w = x.shape
        q, k, v = self.to_qkv(self.norm(x)).view(n, 3 * c, h * w).transpose(1, 2).chunk(3, dim=-1)
        y = F.scaled_dot_product_attention(q.unsqueeze(1), k.unsqueeze(1), v.unsqueeze(1)).squeeze(1)
        return self.proj(y.transpose(1, 2).reshape(n, c, h, w))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + _per_frame(self._frame, x)


class MidBlock(nn.Module):
    def __init__(self, dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.resnets = nn.ModuleList([ResidualBlock(dim, dim, dropout), ResidualBlock(dim, dim, dropout)])
        self.attentions = nn.ModuleList([AttentionBlock(dim)])

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.resnets[0](x)
        return self.resnets[1](self.attentions[0](x))


class ResidualDownBlock(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, res_blocks: int, temporal: bool, down: bool,
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.avg_shortcut = AvgDown3D(in_dim, out_dim, factor_t=2 if temporal else 1, factor_s=2 if down else 1)
        self.resnets = nn.ModuleList(
            [ResidualBlock(in_dim if i == 0 else out_dim, out_dim, dropout) for i in range(res_blocks)]
        )
        self.downsampler = Resample(out_dim, "downsample3d" if temporal else "downsample2d") if down else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = self.avg_shortcut(x)
        for resnet in self.resnets:
            x = resnet(x)
        if self.downsampler is not None:
            x = self.downsampler(x)
        return x + skip


class ResidualUpBlock(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, res_blocks: int, temporal: bool, up: bool,
                 dropout: float = 0.0) -> None:
        super().__init__()
        self.avg_shortcut = DupUp3D(in_dim, out_dim, factor_t=2 if temporal else 1, factor_s=2) if up else None
        self.resnets = nn.ModuleList(
            [ResidualBlock(in_dim if i == 0 else out_dim, out_dim, dropout) for i in range(res_blocks + 1)]
        )
        self.upsampler = (
            Resample(out_dim, "upsample3d" if temporal else "upsample2d", out_dim=out_dim) if up else None
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        skip = self.avg_shortcut(x) if self.avg_shortcut is not None else None
        for resnet in self.resnets:
            x = resnet(x)
        if self.upsampler is not None:
            x = self.upsampler(x)
        return x + skip if skip is not None else x


class Encoder3d(nn.Module):
    def __init__(self, in_channels: int, dim: int, z_dim: int, dim_mult: tuple[int, ...], res_blocks: int,
                 temporal_down: tuple[bool, ...]) -> None:
        super().__init__()
        dims = [dim * m for m in (1, *dim_mult)]
        self.conv_in = CausalConv3d(in_channels, dims[0], 3, padding=1)
        last = len(dim_mult) - 1
        self.down_blocks = nn.ModuleList(
            ResidualDownBlock(i_dim, o_dim, res_blocks, temporal=i != last and temporal_down[i], down=i != last)
            for i, (i_dim, o_dim) in enumerate(zip(dims[:-1], dims[1:]))
        )
        self.mid_block = MidBlock(dims[-1])
        self.norm_out = ChannelRMSNorm(dims[-1])
        self.conv_out = CausalConv3d(dims[-1], z_dim, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.conv_in(x)
        for block in self.down_blocks:
            x = block(x)
        x = self.mid_block(x)
        return self.conv_out(F.silu(self.norm_out(x)))


class Decoder3d(nn.Module):
    def __init__(self, dim: int, z_dim: int, dim_mult: tuple[int, ...], res_blocks: int,
                 temporal_up: tuple[bool, ...], out_channels: int) -> None:
        super().__init__()
        dims = [dim * m for m in (dim_mult[-1], *dim_mult[::-1])]
        self.conv_in = CausalConv3d(z_dim, dims[0], 3, padding=1)
        self.mid_block = MidBlock(dims[0])
        last = len(dim_mult) - 1
        self.up_blocks = nn.ModuleList(
            ResidualUpBlock(i_dim, o_dim, res_blocks, temporal=i != last and temporal_up[i], up=i != last)
            for i, (i_dim, o_dim) in enumerate(zip(dims[:-1], dims[1:]))
        )
        self.norm_out = ChannelRMSNorm(dims[-1])
        self.conv_out = CausalConv3d(dims[-1], out_channels, 3, padding=1)

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        x = self.mid_block(self.conv_in(z))
        for block in self.up_blocks:
            x = block(x)
        return self.conv_out(F.silu(self.norm_out(x)))


def _check_shortcuts(cfg: VaeConfig, stages: int, t_stages: int) -> None:
    """The parameter-free shortcuts regroup channels, so neighbouring widths must divide evenly."""
    enc = [cfg.base_channels * m for m in (1, *cfg.channel_mult)]
    dec = [cfg.decoder_base_channels * m for m in (cfg.channel_mult[-1], *cfg.channel_mult[::-1])]
    for i in range(stages + 1):
        down = i < stages
        temporal = down and i >= stages - t_stages
        up_temporal = down and i < t_stages
        f_enc = (2 if temporal else 1) * (4 if down else 1)
        f_dec = (2 if up_temporal else 1) * 4
        if (enc[i] * f_enc) % enc[i + 1] or (down and (dec[i + 1] * f_dec) % dec[i]):
            raise UserError(
                f"model.vae.channel_mult {list(cfg.channel_mult)} does not fit the shortcut regrouping at stage {i}: "
                "each width times its resampling factor must be a multiple of the next width"
            )


class CausalVideoVAE(nn.Module):
    """Video <-> normalised latents; `encode`, `decode` for the frozen model, `forward` for pretraining."""

    def __init__(self, cfg: VaeConfig) -> None:
        super().__init__()
        stages = len(cfg.channel_mult) - 1
        if stages < 1:
            raise UserError("model.vae.channel_mult needs at least two entries")
        if cfg.spatial_stride != PATCH * 2**stages:
            raise UserError(
                f"model.vae.spatial_stride must be {PATCH * 2**stages} (2x2 patchify and "
                f"{stages} stride-2 stages from channel_mult), got {cfg.spatial_stride}"
            )
        t_stages = int(round(math.log2(cfg.temporal_stride))) if cfg.temporal_stride >= 1 else -1
        if t_stages < 0 or 2**t_stages != cfg.temporal_stride or t_stages > stages:
            raise UserError(
                f"model.vae.temporal_stride must be a power of two of at most {2**stages}, got {cfg.temporal_stride}"
            )
        if cfg.latent_channels < 1 or cfg.base_channels < 1 or cfg.decoder_base_channels < 1 or cfg.res_blocks < 1:
            raise UserError("model.vae channel counts and res_blocks must be positive")
        _check_shortcuts(cfg, stages, t_stages)
        self.cfg = cfg
        self.latent_channels = cfg.latent_channels
        self.temporal_stride = cfg.temporal_stride
        self.spatial_stride = cfg.spatial_stride
        # the temporal stages are the last ones (Wan2.2: [False, True, True]); the decoder mirrors them
        temporal_down = tuple([False] * (stages - t_stages) + [True] * t_stages)
        z = cfg.latent_channels
        self.encoder = Encoder3d(3 * PATCH * PATCH, cfg.base_channels, 2 * z, cfg.channel_mult, cfg.res_blocks,
                                 temporal_down)
        self.quant_conv = CausalConv3d(2 * z, 2 * z, 1)
        self.post_quant_conv = CausalConv3d(z, z, 1)
        self.decoder = Decoder3d(cfg.decoder_base_channels, z, cfg.channel_mult, cfg.res_blocks,
                                 temporal_down[::-1], 3 * PATCH * PATCH)
        self.register_buffer("latent_mean", torch.zeros(z))
        self.register_buffer("latent_std", torch.ones(z))

    def latent_shape(self, frames: int, height: int, width: int) -> tuple[int, int, int, int]:
        """(C, T', h, w) of the latents of a `frames` x `height` x `width` clip."""
        return (self.latent_channels, 1 + (frames - 1) // self.temporal_stride,
                height // self.spatial_stride, width // self.spatial_stride)

    def _check_video(self, video: torch.Tensor) -> None:
        if video.dim() != 5 or video.shape[1] != 3:
            raise UserError(f"VAE input must be [B, 3, T, H, W], got {tuple(video.shape)}")
        _, _, t, h, w = video.shape
        if (t - 1) % self.temporal_stride:
            raise UserError(f"VAE input needs 1 + {self.temporal_stride}k frames, got {t}")
        if h % self.spatial_stride or w % self.spatial_stride:
            raise UserError(f"VAE input height and width must be multiples of {self.spatial_stride}, got {h}x{w}")

    def _stats_view(self, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        shape = (1, -1, 1, 1, 1)
        return self.latent_mean.view(shape).to(like.dtype), self.latent_std.view(shape).to(like.dtype)

    def encode_posterior(self, video: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Un-normalised posterior (mean, log-variance), each [B, C, 1+(T-1)/4, H/16, W/16]."""
        self._check_video(video)
        moments = self.quant_conv(self.encoder(patchify(video)))
        mean, logvar = moments.chunk(2, dim=1)
        return mean, logvar.clamp(*LOGVAR_RANGE)

    def encode(self, video: torch.Tensor) -> torch.Tensor:
        """Video [B, 3, T, H, W] in [-1, 1] -> normalised posterior-mean latents."""
        mean, _ = self.encode_posterior(video)
        mu, sd = self._stats_view(mean)
        return (mean - mu) / sd

    def decode_raw(self, z: torch.Tensor) -> torch.Tensor:
        """Un-normalised latents -> unclamped video (the training path)."""
        return unpatchify(self.decoder(self.post_quant_conv(z)))

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Normalised latents [B, C, T', h, w] -> video [B, 3, 1+4(T'-1), 16h, 16w] clamped to [-1, 1]."""
        if latents.dim() != 5 or latents.shape[1] != self.latent_channels:
            raise UserError(f"VAE latents must be [B, {self.latent_channels}, T, h, w], got {tuple(latents.shape)}")
        mu, sd = self._stats_view(latents)
        return self.decode_raw(latents * sd + mu).clamp(-1.0, 1.0)

    def forward(self, video: torch.Tensor, generator: torch.Generator | None = None,
                sample: bool = True) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Reconstruction (unclamped), posterior mean and log-variance; samples z when `sample`."""
        mean, logvar = self.encode_posterior(video)
        z = mean
        if sample:
            noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
            z = mean + torch.exp(0.5 * logvar) * noise
        return self.decode_raw(z), mean, logvar
