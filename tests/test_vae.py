"""Causal video VAE: shapes, exact causality, training, latent statistics, image metrics."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch

from wnm3d_cli.errors import UserError
from wnm3d_cli.models.vae import CausalVideoVAE, patchify, unpatchify
from wnm3d_cli.recipe import VaeConfig, load_recipe
from wnm3d_cli.train.pretrain import (
    evaluate_vae,
    fit_latent_stats,
    learning_rate,
    psnr,
    ssim,
    train_vae,
    vae_loss,
)

TINY = VaeConfig(kind="embedded", latent_channels=4, base_channels=8, decoder_base_channels=8, res_blocks=1)


def tiny_vae(seed: int = 0) -> CausalVideoVAE:
    torch.manual_seed(seed)
    return CausalVideoVAE(TINY).eval()


def smooth_video(b=1, t=5, h=32, w=32, seed=0) -> torch.Tensor:
    """A moving low-frequency pattern in [-1, 1] (learnable in a few steps)."""
    g = torch.Generator().manual_seed(seed)
    phase = torch.rand(b, 3, 1, 1, 1, generator=g) * 6.28
    tt = torch.arange(t).view(1, 1, t, 1, 1) * 0.3
    yy = torch.linspace(0, 3.14, h).view(1, 1, 1, h, 1)
    xx = torch.linspace(0, 3.14, w).view(1, 1, 1, 1, w)
    return 0.8 * torch.sin(xx + yy * 0.5 + tt + phase)


@pytest.mark.parametrize("frames", [1, 5, 9])
def test_shapes_for_1_plus_4k_frames(frames):
    vae = tiny_vae()
    video = torch.rand(2, 3, frames, 32, 48) * 2 - 1
    with torch.no_grad():
        z = vae.encode(video)
        out = vae.decode(z)
    assert z.shape == (2, 4, 1 + (frames - 1) // 4, 2, 3)
    assert vae.latent_shape(frames, 32, 48) == tuple(z.shape[1:])
    assert out.shape == video.shape
    assert out.min() >= -1 and out.max() <= 1


def test_encoder_is_causal_exactly():
    """Changing frame j changes latents i >= ceil(j/4) and leaves every latent i < ceil(j/4) untouched.

    So latent 0 depends on frame 0 only and latent i on frames <= 4i.
    """
    vae = tiny_vae()
    video = torch.rand(1, 3, 9, 32, 32) * 2 - 1
    with torch.no_grad():
        base = vae.encode(video)
        for j in range(9):
            changed = video.clone()
            changed[:, :, j] = torch.rand(3, 32, 32) * 2 - 1
            z = vae.encode(changed)
            first = math.ceil(j / 4)
            for i in range(base.shape[2]):
                delta = (z[:, :, i] - base[:, :, i]).abs().max().item()
                if i < first:
                    assert delta == 0.0, (j, i, delta)
                else:
                    assert delta > 1e-4, (j, i, delta)


def test_decoder_is_causal_exactly():
    """Latent 0 decodes to frame 0; latent i >= 1 to frames 4i-3..4i: no frame depends on a later latent."""
    vae = tiny_vae()
    z = torch.randn(1, 4, 3, 2, 2)
    with torch.no_grad():
        base = vae.decode_raw(z)
        for i in range(3):
            changed = z.clone()
            changed[:, :, i] += 1.0
            out = vae.decode_raw(changed)
            first = 0 if i == 0 else 4 * i - 3
            for f in range(base.shape[2]):
                delta = (out[:, :, f] - base[:, :, f]).abs().max().item()
                assert (delta == 0.0) == (f < first), (i, f, delta)


def test_patchify_round_trip_and_layout():
    x = torch.arange(2 * 3 * 2 * 4 * 6, dtype=torch.float32).view(2, 3, 2, 4, 6)
    p = patchify(x)
    assert p.shape == (2, 12, 2, 2, 3)
    assert torch.equal(unpatchify(p), x)
    # channel order (c, col offset, row offset): channel 1 holds pixel (row 0, col 0) row-offset 1
    assert p[0, 1, 0, 0, 0] == x[0, 0, 0, 1, 0]
    assert p[0, 2, 0, 0, 0] == x[0, 0, 0, 0, 1]


def test_training_steps_reduce_reconstruction_error():
    vae = tiny_vae()
    video = smooth_video(t=5, h=16, w=32)
    with torch.no_grad():
        before = (vae.decode_raw(vae.encode_posterior(video)[0]) - video).abs().mean().item()
    result = train_vae(vae, [{"video": video}] * 25, steps=25, lr=3e-3, seed=1)
    with torch.no_grad():
        after = (vae.decode_raw(vae.encode_posterior(video)[0]) - video).abs().mean().item()
    assert result.step == 25 and len(result.losses) == 25
    assert after < 0.8 * before
    assert np.mean(result.losses[-5:]) < np.mean(result.losses[:5])


def test_training_is_deterministic_and_resumable():
    video = smooth_video(b=2, t=5, h=32, w=32, seed=3)
    batches = [{"video": video + 0.01 * i} for i in range(4)]
    straight = tiny_vae(seed=5)
    train_vae(straight, batches, steps=4, lr=1e-3, seed=9, crop=(16, 16))
    resumed = tiny_vae(seed=5)
    first = train_vae(resumed, batches[:2], steps=4, lr=1e-3, seed=9, crop=(16, 16))
    assert first.step == 2
    copy_state = copy.deepcopy(first.optimizer_state)
    train_vae(resumed, batches[2:], steps=4, lr=1e-3, seed=9, crop=(16, 16), start_step=2,
              optimizer_state=copy_state)
    for (name, a), (_, b) in zip(straight.state_dict().items(), resumed.state_dict().items()):
        assert torch.equal(a, b), name


def test_loss_terms():
    vae = tiny_vae()
    video = smooth_video()
    loss, parts = vae_loss(vae, video, torch.Generator().manual_seed(0), kl_weight=0.0, ssim_weight=0.0)
    assert loss.item() == pytest.approx(parts["l1"], rel=1e-6)
    _, parts = vae_loss(vae, video, torch.Generator().manual_seed(0), kl_weight=1.0, ssim_weight=0.5)
    assert parts["kl"] >= 0 and -1 <= parts["ssim"] <= 1


def test_fit_latent_stats_normalises_latents():
    vae = tiny_vae()
    videos = [smooth_video(b=2, seed=s) for s in range(3)]
    mean, std = fit_latent_stats(vae, videos)
    assert mean.shape == std.shape == (4,)
    with torch.no_grad():
        z = torch.cat([vae.encode(v) for v in videos]).transpose(0, 1).reshape(4, -1)
        assert torch.allclose(z.mean(1), torch.zeros(4), atol=1e-4)
        assert torch.allclose(z.std(1, unbiased=False), torch.ones(4), atol=1e-3)
        # decode undoes the normalisation: the frozen round trip is unchanged by the statistics
        raw = vae.decode_raw(vae.encode_posterior(videos[0])[0]).clamp(-1, 1)
        assert torch.allclose(vae.decode(vae.encode(videos[0])), raw, atol=1e-5)
    assert "latent_mean" in vae.state_dict() and "latent_std" in vae.state_dict()


def test_evaluate_vae_reports_psnr_and_ssim():
    vae = tiny_vae()
    metrics = evaluate_vae(vae, [{"video": smooth_video()}, smooth_video(seed=1)])
    assert metrics["frames"] == 10
    assert 0 < metrics["psnr"] < 60 and -1 <= metrics["ssim"] <= 1


def test_psnr_hand_values():
    x = torch.zeros(2, 3, 8, 8)
    y = torch.full((2, 3, 8, 8), 0.1)
    assert torch.allclose(psnr(x, y), torch.full((2,), 20.0))
    y = torch.full((1, 1, 4, 4), 0.5)
    assert psnr(torch.zeros(1, 1, 4, 4), y).item() == pytest.approx(10 * math.log10(1 / 0.25))
    assert psnr(x, x).isinf().all()


def test_ssim_identity_and_constant_images():
    x = torch.rand(3, 3, 24, 24)
    assert torch.allclose(ssim(x, x), torch.ones(3), atol=1e-6)
    # two constant images: variances vanish, SSIM = (2ab + C1) / (a^2 + b^2 + C1)
    a, b, c1 = 0.2, 0.6, 0.01**2
    got = ssim(torch.full((1, 1, 16, 16), a), torch.full((1, 1, 16, 16), b)).item()
    assert got == pytest.approx((2 * a * b + c1) / (a * a + b * b + c1), rel=1e-5)


def test_ssim_single_window_by_hand():
    """An 11x11 image has exactly one window: compare with the formula written out in numpy."""
    rng = np.random.default_rng(0)
    x = rng.random((11, 11))
    y = np.clip(x + 0.1 * rng.standard_normal((11, 11)), 0, 1)
    g1 = np.exp(-((np.arange(11) - 5.0) ** 2) / (2 * 1.5**2))
    w = np.outer(g1, g1)
    w /= w.sum()
    mx, my = (w * x).sum(), (w * y).sum()
    vx, vy = (w * x * x).sum() - mx**2, (w * y * y).sum() - my**2
    cxy = (w * x * y).sum() - mx * my
    c1, c2 = 0.01**2, 0.03**2
    want = (2 * mx * my + c1) * (2 * cxy + c2) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    got = ssim(torch.tensor(x).view(1, 1, 11, 11), torch.tensor(y).view(1, 1, 11, 11)).item()
    assert got == pytest.approx(want, rel=1e-4)


def test_learning_rate_schedule():
    assert learning_rate(0, 1000, 1.0) == pytest.approx(1 / 50)
    assert learning_rate(49, 1000, 1.0) == pytest.approx(1.0)
    assert learning_rate(1000, 1000, 1.0) == pytest.approx(0.1)


def test_bad_inputs_raise_user_errors():
    vae = tiny_vae()
    with pytest.raises(UserError, match="1 \\+ 4k"):
        vae.encode(torch.zeros(1, 3, 4, 32, 32))
    with pytest.raises(UserError, match="multiples of 16"):
        vae.encode(torch.zeros(1, 3, 5, 24, 32))
    with pytest.raises(UserError, match="spatial_stride"):
        CausalVideoVAE(VaeConfig(kind="embedded", channel_mult=(1, 2), base_channels=8, decoder_base_channels=8))
    with pytest.raises(UserError, match="channel_mult"):
        CausalVideoVAE(VaeConfig(kind="embedded", channel_mult=(1, 2, 4, 8), base_channels=8,
                                 decoder_base_channels=8))
    with pytest.raises(UserError, match="crop"):
        train_vae(vae, [{"video": smooth_video()}], steps=1, lr=1e-3, crop=(20, 16))


def test_wan22_scale_on_meta_device():
    """kind = "wan2.2": the paper's shapes (33 frames of 160x320 -> 48 x 9 x 10 x 20) at full size."""
    with torch.device("meta"):
        vae = CausalVideoVAE(VaeConfig())
        z = vae.encode(torch.empty(1, 3, 33, 160, 320))
        video = vae.decode(z)
    assert z.shape == (1, 48, 9, 10, 20)
    assert video.shape == (1, 3, 33, 160, 320)
    n = sum(p.numel() for p in vae.parameters())
    assert 6.5e8 < n < 7.5e8
    names = set(dict(vae.named_parameters()))
    for key in ("encoder.conv_in.weight", "encoder.down_blocks.1.downsampler.time_conv.weight",
                "encoder.down_blocks.0.resnets.1.norm1.gamma", "encoder.mid_block.attentions.0.to_qkv.weight",
                "quant_conv.weight", "post_quant_conv.weight", "decoder.up_blocks.0.upsampler.time_conv.weight",
                "decoder.up_blocks.2.upsampler.resample.1.weight", "decoder.conv_out.weight"):
        assert key in names, key
    assert dict(vae.named_parameters())["encoder.down_blocks.0.resnets.0.norm1.gamma"].shape == (160, 1, 1, 1)


@pytest.mark.parametrize("name", ["smoke", "cpu"])
def test_recipe_vaes_build(name):
    cfg = load_recipe(name).model.vae
    with torch.device("meta"):
        vae = CausalVideoVAE(cfg)
        z = vae.encode(torch.empty(1, 3, 9, 64, 128))
    assert z.shape == (1, cfg.latent_channels, 3, 4, 8)
