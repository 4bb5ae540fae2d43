"""Small primitives shared by several models: RMS norms and the causal 3-D convolution.

Parameter names and shapes follow the Wan2.2 code (`weight` for token RMSNorm, `gamma` for the
VAE's channel RMSNorm) so that reference state dicts map by name.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


class RMSNorm(nn.Module):
    """RMS normalisation over the last dimension (token layout), learned per-channel scale `weight`."""

    def __init__(self, dim: int, eps: float = 1e-6, affine: bool = True) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim)) if affine else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = x.float() * torch.rsqrt(x.float().pow(2).mean(-1, keepdim=True) + self.eps)
        y = y.type_as(x)
        return y * self.weight if self.weight is not None else y


class ChannelRMSNorm(nn.Module):
    """RMS normalisation over the channel axis of a channels-first map (Wan VAE's `RMS_norm`).

    `spatial_dims` is 3 for video `[B, C, T, H, W]` and 2 for images `[B, C, H, W]`; it fixes the
    broadcast shape of `gamma` to the reference checkpoint's. Like the reference it uses
    ``normalize(x) * sqrt(C)``, i.e. RMS without an epsilon inside the root (normalize clamps the norm).
    """

    def __init__(self, dim: int, spatial_dims: int = 3, bias: bool = False) -> None:
        super().__init__()
        shape = (dim,) + (1,) * spatial_dims
        self.scale = dim**0.5
        self.gamma = nn.Parameter(torch.ones(shape))
        self.bias = nn.Parameter(torch.zeros(shape)) if bias else None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.normalize(x, dim=1) * self.scale * self.gamma
        return y + self.bias if self.bias is not None else y


class CausalConv3d(nn.Conv3d):
    """Conv3d whose temporal receptive field lies entirely in the past.

    The temporal padding the caller asks for (p) is applied as 2p zero frames before the first frame
    and none after, so output frame t sees input frames <= t (stride 1). Spatial padding stays
    symmetric. Weights keep the plain Conv3d layout (`weight`, `bias`).
    """

    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int, int],
        stride: int | tuple[int, int, int] = 1,
        padding: int | tuple[int, int, int] = 0,
    ) -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride=stride, padding=padding)
        pt, ph, pw = self.padding
        self._causal_padding = (pw, pw, ph, ph, 2 * pt, 0)
        self.padding = (0, 0, 0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = F.pad(x, self._causal_padding)
        if x.shape[0] == 1 and x.device.type == "cpu" and x.dtype == torch.float32 and _MKLDNN:
            # PyTorch sends batch-1 CPU conv3d to its slow reference kernel (about 10x slower
            # than oneDNN on this model's shapes); call the oneDNN kernel directly instead.
            return torch.mkldnn_convolution(x, self.weight, self.bias, [0, 0, 0], list(self.stride),
                                            list(self.dilation), self.groups)
        return super().forward(x)


_MKLDNN = torch.backends.mkldnn.is_available() and hasattr(torch, "mkldnn_convolution")
