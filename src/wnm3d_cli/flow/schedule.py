"""Flow-matching time: the shifted sigma schedule, its timestep weights, and the sampler grid.

Convention (paper eq. flow_path): ``x_sigma = (1 - sigma) x_data + sigma eps``, so sigma = 1 is pure
noise and sigma = 0 is data. Everything here is a pure function of integers and the shift.

Training (paper eq. app_flow_timestep_sampling, shift 5 written generally):

    s_k     = 1 - k / T,                k in {0, ..., T-1}
    sigma_k = shift s_k / (1 + (shift - 1) s_k)

so k = 0 is pure noise (sigma 1) and k = T-1 is the least noisy index (sigma ~ 0.00498 at the
paper's T = 1000, shift 5).

Timestep weights (paper eq. app_flow_timestep_weight):

    q_k = exp(-2 (sigma_k - 1/2)^2),   w_k = T (q_k - q_min) / sum_j (q_j - q_min)

which have unit mean over the T indices and vanish at the index farthest from sigma = 1/2.

Inference (Wan2.2 / DreamZero ``FlowUniPCMultistepScheduler.set_timesteps`` as used by DreamZero's
joint sampler): the unshifted grid runs linearly from the largest training sigma of the unshifted
table, ``1 - 1/T``, down to 0 in ``steps`` equal intervals, then every point is shifted:

    sigma_i = shift u_i / (1 + (shift - 1) u_i),   u_i = (1 - 1/T)(1 - i / steps),   i = 0..steps

so ``sigma_0 = 0.99980`` (T = 1000, shift 5), ``sigma_steps = 0`` exactly, and the grid is
strictly decreasing. Transition ``i`` (zero-based, i = 0..steps-1) goes from ``sigma_i`` to
``sigma_{i+1}``; these are the indices of the paper's Stage-III strata.

Block zero (the current frame I_t): during training it gets its own index from the same schedule
(column 0 of :func:`sample_block_indices`); at inference its latent is the VAE encoding of the known
frame and it is held clean at sigma 0 (DreamZero conditions the first frame at timestep 0), see
:func:`wnm3d_cli.flow.samplers.ode_sample`.
"""

from __future__ import annotations

import torch
from torch import Tensor


def shift_sigma(s, shift: float = 5.0):
    """The time shift ``shift s / (1 + (shift - 1) s)``; maps [0, 1] onto itself, monotonically."""
    return shift * s / (1.0 + (shift - 1.0) * s)


def train_sigma(k, shift: float = 5.0, T: int = 1000, dtype: torch.dtype = torch.float32) -> Tensor:
    """Sigma of training index (or index tensor) ``k`` on the shifted schedule."""
    k = torch.as_tensor(k)
    if k.dtype.is_floating_point:
        raise ValueError("training indices must be integers")
    if bool(((k < 0) | (k >= T)).any()):
        raise ValueError(f"training indices must lie in [0, {T})")
    s = 1.0 - k.to(torch.float64) / T
    return shift_sigma(s, shift).to(dtype)


def timestep_weights(shift: float = 5.0, T: int = 1000, dtype: torch.dtype = torch.float32) -> Tensor:
    """Weight ``w_k`` of every training index, shape ``[T]``; mean 1, minimum 0."""
    sigma = train_sigma(torch.arange(T), shift, T, dtype=torch.float64)
    q = torch.exp(-2.0 * (sigma - 0.5) ** 2)
    q = q - q.min()
    total = q.sum()
    if not bool(total > 0):
        raise ValueError("timestep weights are degenerate: every sigma is equally far from 1/2")
    return (T * q / total).to(dtype)


def sample_block_indices(batch: int, blocks: int, generator: torch.Generator | None = None,
                         T: int = 1000, device=None) -> Tensor:
    """Training indices ``[batch, 1 + blocks]``, uniform on {0..T-1}, all independent.

    Column 0 is block zero (the current-frame latent), drawn on its own. Column b >= 1 is the
    single index of future block b: the caller uses it for both the visual block and its action
    block, which is how the two share sigma_b (their Gaussian noises stay independent).
    """
    if batch < 1 or blocks < 1:
        raise ValueError("batch and blocks must be positive")
    return torch.randint(0, T, (batch, 1 + blocks), generator=generator, device=device)


def inference_sigmas(steps: int = 16, shift: float = 5.0, T: int = 1000,
                     dtype: torch.dtype = torch.float32) -> Tensor:
    """The ``steps + 1`` sampler sigmas, strictly decreasing from ``shift(1 - 1/T)`` to exactly 0."""
    if steps < 1:
        raise ValueError("the sampler needs at least one step")
    u = torch.linspace(1.0 - 1.0 / T, 0.0, steps + 1, dtype=torch.float64)
    sigma = shift_sigma(u, shift)
    sigma[-1] = 0.0
    return sigma.to(dtype)


def latent_frames_per_block(frames_per_block: int, temporal_stride: int) -> int:
    """Latent frames one future block occupies (paper: 8 RGB frames / stride 4 = 2)."""
    if frames_per_block % temporal_stride:
        raise ValueError("frames_per_block must be a multiple of the VAE temporal stride")
    return frames_per_block // temporal_stride
