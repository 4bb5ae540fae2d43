"""Flow matching: schedule, weights, L_WA, the ODE sampler with CFG and the reverse-SDE transition."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from wnm3d_cli.errors import UserError
from wnm3d_cli.flow import (action_token_values, drop_conditions, draw_sde_noises, inference_sigmas,
                            joint_log_prob, joint_sde_step, latent_frames_per_block, make_flow_batch, ode_sample,
                            replay_log_prob, sample_block_indices, sde_log_prob, sde_mean_std, sde_sample, sde_step,
                            shift_sigma, timestep_weights, train_sigma, video_frame_values, world_action_loss)

# A tiny analogue of the paper layout: V_0 = 1 latent frame, 2 future blocks x 2 latent frames,
# 4 actions per block, 5-wide padded actions with 3 real dims.
B, C, H, W = 2, 3, 2, 2
BLOCKS, FPB, F0, APB, WIDTH, DIMS = 2, 2, 1, 4, 5, 3
T_LAT = F0 + BLOCKS * FPB


def _data(seed=0):
    g = torch.Generator().manual_seed(seed)
    x0_v = torch.randn(B, C, T_LAT, H, W, generator=g)
    eps_v = torch.randn(B, C, T_LAT, H, W, generator=g)
    x0_a = torch.randn(B, BLOCKS * APB, WIDTH, generator=g)
    eps_a = torch.randn(B, BLOCKS * APB, WIDTH, generator=g)
    return x0_v, eps_v, x0_a, eps_a


def _straight_field(x0_v, x0_a, seen=None):
    """The exact velocity of the straight path through x0: v = (x - x0) / sigma, per block."""

    def fn(video, action, sigma_blocks):
        if seen is not None:
            seen.append(sigma_blocks.clone())
        sv = video_frame_values(sigma_blocks, FPB, F0)[:, None, :, None, None]
        sa = action_token_values(sigma_blocks, APB)[:, :, None]
        v_video = torch.where(sv > 0, (video - x0_v) / sv.clamp_min(1e-12), torch.zeros_like(video))
        return v_video, (action - x0_a) / sa

    return fn


# --- schedule ----------------------------------------------------------------------------------

def test_train_sigma_hand_values_and_monotonic():
    s = train_sigma(torch.tensor([0, 500, 999]), dtype=torch.float64)
    assert s[0].item() == pytest.approx(1.0, abs=1e-12)
    assert s[1].item() == pytest.approx(5 * 0.5 / (1 + 4 * 0.5), abs=1e-12)  # 0.8333...
    assert s[2].item() == pytest.approx(5 * 0.001 / (1 + 4 * 0.001), abs=1e-12)  # 0.00498...
    assert s[2].item() == pytest.approx(0.004980, abs=1e-6)
    full = train_sigma(torch.arange(1000), dtype=torch.float64)
    assert bool((full[1:] < full[:-1]).all())
    assert train_sigma(250, shift=1.0).item() == pytest.approx(0.75)
    with pytest.raises(ValueError):
        train_sigma(1000)
    with pytest.raises(ValueError):
        train_sigma(torch.tensor([0.5]))


def test_timestep_weights_unit_mean_non_negative_min_zero():
    w = timestep_weights(5.0, 1000, dtype=torch.float64)
    assert w.shape == (1000,)
    assert w.mean().item() == pytest.approx(1.0, abs=1e-12)
    assert w.min().item() == 0.0 and bool((w >= 0).all())
    # independent evaluation of eq. app_flow_timestep_weight
    k = np.arange(1000)
    sb = 1 - k / 1000
    sigma = 5 * sb / (1 + 4 * sb)
    q = np.exp(-2 * (sigma - 0.5) ** 2)
    ref = 1000 * (q - q.min()) / (q - q.min()).sum()
    np.testing.assert_allclose(w.numpy(), ref, rtol=1e-12, atol=1e-12)
    assert int(w.argmax()) == int(np.argmin(np.abs(sigma - 0.5)))
    assert timestep_weights(3.0, 100).mean().item() == pytest.approx(1.0, abs=1e-6)


def test_inference_sigmas_formula():
    s = inference_sigmas(16, 5.0, 1000, dtype=torch.float64)
    assert s.shape == (17,)
    assert s[-1].item() == 0.0
    assert bool((s[1:] < s[:-1]).all())
    assert s[0].item() == pytest.approx(5 * 0.999 / (1 + 4 * 0.999), abs=1e-12)  # 0.99980
    u8 = 0.999 * (1 - 8 / 16)
    assert s[8].item() == pytest.approx(5 * u8 / (1 + 4 * u8), abs=1e-12)
    u15 = 0.999 / 16
    assert s[15].item() == pytest.approx(5 * u15 / (1 + 4 * u15), abs=1e-12)  # 0.2498
    assert shift_sigma(torch.tensor(0.0)).item() == 0.0


def test_sample_block_indices_shapes_and_block_zero_independent():
    g = torch.Generator().manual_seed(0)
    idx = sample_block_indices(20000, 4, g)
    assert idx.shape == (20000, 5) and idx.dtype == torch.long
    assert int(idx.min()) >= 0 and int(idx.max()) <= 999
    x = idx.double()
    corr = torch.corrcoef(x.T)
    off = corr - torch.eye(5, dtype=torch.float64)
    assert off.abs().max().item() < 0.03  # std of a null correlation here is ~0.007
    assert (idx[:, 0] == idx[:, 1]).double().mean().item() < 0.01  # ~1/1000 by chance
    assert x.mean().item() == pytest.approx(499.5, abs=10)
    again = sample_block_indices(20000, 4, torch.Generator().manual_seed(0))
    assert torch.equal(idx, again)


def test_latent_frames_per_block():
    assert latent_frames_per_block(8, 4) == 2
    with pytest.raises(ValueError):
        latent_frames_per_block(6, 4)


# --- loss --------------------------------------------------------------------------------------

def test_layout_helpers():
    vals = torch.tensor([[10.0, 1.0, 2.0]])
    assert video_frame_values(vals, 2, 1).tolist() == [[10.0, 1.0, 1.0, 2.0, 2.0]]
    assert action_token_values(vals, 3).tolist() == [[1.0, 1.0, 1.0, 2.0, 2.0, 2.0]]


def test_make_flow_batch_shares_sigma_between_visual_and_action_block():
    g = torch.Generator().manual_seed(3)
    batch = 64
    idx = sample_block_indices(batch, BLOCKS, g)
    video = torch.zeros(batch, C, T_LAT, H, W)
    action = torch.zeros(batch, BLOCKS * APB, WIDTH)
    fb = make_flow_batch(video, action, idx, actions_per_block=APB, generator=g)
    # with x_data = 0 the noisy input is sigma * eps and the target is eps
    sv = fb.video_noisy / fb.video_target
    sa = fb.action_noisy / fb.action_target
    expect = train_sigma(idx)
    for b in range(1, BLOCKS + 1):
        frames = sv[:, :, F0 + (b - 1) * FPB:F0 + b * FPB]
        tokens = sa[:, (b - 1) * APB:b * APB]
        torch.testing.assert_close(frames, expect[:, b, None, None, None, None].expand_as(frames))
        torch.testing.assert_close(tokens, expect[:, b, None, None].expand_as(tokens))
    torch.testing.assert_close(sv[:, :, 0], expect[:, 0, None, None, None].expand_as(sv[:, :, 0]))
    torch.testing.assert_close(fb.weight_blocks, timestep_weights()[idx])
    # the two noises are independent draws
    ev, ea = fb.video_target.flatten(), fb.action_target.flatten()
    n = min(ev.numel(), ea.numel())
    assert abs(torch.corrcoef(torch.stack([ev[:n], ea[:n]]))[0, 1].item()) < 0.1


def test_world_action_loss_hand_value():
    v_video = torch.tensor([2.0, 3.0]).reshape(1, 1, 2, 1, 1)
    u_video = torch.zeros_like(v_video)
    w_video = torch.tensor([[0.5, 2.0]])  # V_0 weight, block-1 weight
    v_action = torch.tensor([[[1.0, 7.0], [2.0, -9.0]]])  # 2 tokens of width 2, second dim padded
    u_action = torch.zeros_like(v_action)
    mask = torch.tensor([1.0, 0.0])
    w_action = w_video[:, 1:]
    total, parts = world_action_loss(v_video, u_video, w_video, v_action, u_action, w_action, mask, 1.0)
    visual = (0.5 * 4 + 2.0 * 9) / 2
    action = 2.0 * (1 + 4) / 4  # masked residuals stay in the denominator ("same reduction")
    assert parts["visual"].item() == pytest.approx(visual)
    assert parts["action"].item() == pytest.approx(action)
    assert total.item() == pytest.approx(visual + action)
    total2, _ = world_action_loss(v_video, u_video, w_video, v_action, u_action, w_action, mask, 0.5)
    assert total2.item() == pytest.approx(visual + 0.5 * action)
    _, valid = world_action_loss(v_video, u_video, w_video, v_action, u_action, w_action, mask, 1.0,
                                 action_reduction="valid")
    assert valid["action"].item() == pytest.approx(2.0 * (1 + 4) / 2)


def test_masked_action_loss_ignores_padded_dims_and_zero_weight_blocks():
    x0_v, eps_v, x0_a, eps_a = _data(1)
    g = torch.Generator().manual_seed(5)
    w = torch.rand(B, 1 + BLOCKS, generator=g) + 0.1
    mask = torch.tensor([1.0] * DIMS + [0.0] * (WIDTH - DIMS))
    pred_a = torch.randn(B, BLOCKS * APB, WIDTH, generator=g)
    base, _ = world_action_loss(x0_v, eps_v, w, pred_a, eps_a, w[:, 1:], mask, 1.0)
    changed = pred_a.clone()
    changed[..., DIMS:] += 100.0
    again, _ = world_action_loss(x0_v, eps_v, w, changed, eps_a, w[:, 1:], mask, 1.0)
    assert again.item() == pytest.approx(base.item(), rel=1e-6)
    changed[..., 0] += 1.0
    assert world_action_loss(x0_v, eps_v, w, changed, eps_a, w[:, 1:], mask, 1.0)[0].item() != \
        pytest.approx(base.item(), rel=1e-6)
    # a block with weight 0 contributes nothing, whatever its error
    w0 = w.clone()
    w0[:, 2] = 0.0
    p_v = x0_v.clone()
    ref, _ = world_action_loss(p_v, eps_v, w0, pred_a, eps_a, w0[:, 1:], mask, 1.0)
    p_v[:, :, F0 + FPB:] += 50.0
    pred_b = pred_a.clone()
    pred_b[:, APB:] += 50.0
    out, _ = world_action_loss(p_v, eps_v, w0, pred_b, eps_a, w0[:, 1:], mask, 1.0)
    assert out.item() == pytest.approx(ref.item(), rel=1e-6)
    with pytest.raises(ValueError):
        world_action_loss(x0_v, eps_v, w, pred_a, eps_a, w, mask, 1.0)


def test_drop_conditions():
    g = torch.Generator().manual_seed(0)
    m = drop_conditions(10000, 0.1, g)
    assert m.dtype == torch.bool and m.shape == (10000,)
    assert m.double().mean().item() == pytest.approx(0.1, abs=0.02)
    assert not drop_conditions(100, 0.0, g).any()
    assert torch.equal(drop_conditions(50, 0.3, torch.Generator().manual_seed(4)),
                       drop_conditions(50, 0.3, torch.Generator().manual_seed(4)))
    with pytest.raises(ValueError):
        drop_conditions(4, 1.0, g)


# --- ODE sampler -------------------------------------------------------------------------------

def test_ode_sampler_reproduces_a_linear_flow_exactly():
    x0_v, eps_v, x0_a, eps_a = _data(2)
    sigmas = inference_sigmas(16)
    s0 = float(sigmas[0])
    video0 = (1 - s0) * x0_v + s0 * eps_v
    action0 = (1 - s0) * x0_a + s0 * eps_a

    def constant(video, action, sigma_blocks):
        return eps_v - x0_v, eps_a - x0_a

    v, a = ode_sample(constant, video0, action0, sigmas, blocks=BLOCKS)
    torch.testing.assert_close(v, x0_v, atol=1e-6, rtol=0)
    torch.testing.assert_close(a, x0_a, atol=1e-6, rtol=0)
    # the state-dependent exact field keeps every Euler iterate on the straight path
    v, a = ode_sample(_straight_field(x0_v, x0_a), video0, action0, sigmas, blocks=BLOCKS)
    torch.testing.assert_close(v, x0_v, atol=1e-6, rtol=0)
    torch.testing.assert_close(a, x0_a, atol=1e-6, rtol=0)


def test_ode_sampler_holds_block_zero_clean():
    x0_v, eps_v, x0_a, eps_a = _data(3)
    sigmas = inference_sigmas(16)
    s0 = float(sigmas[0])
    seen = []
    block0 = x0_v[:, :, :F0]
    v, a = ode_sample(_straight_field(x0_v, x0_a, seen), eps_v, (1 - s0) * x0_a + s0 * eps_a, sigmas,
                      blocks=BLOCKS, video_block0=block0)
    assert torch.equal(v[:, :, :F0], block0)
    s0v = (1 - s0) * x0_v + s0 * eps_v
    v2, _ = ode_sample(_straight_field(x0_v, x0_a), s0v, (1 - s0) * x0_a + s0 * eps_a, sigmas, blocks=BLOCKS,
                       video_block0=block0)
    torch.testing.assert_close(v2, x0_v, atol=1e-6, rtol=0)
    assert len(seen) == 16
    for i, sb in enumerate(seen):
        assert sb.shape == (B, 1 + BLOCKS)
        assert bool((sb[:, 0] == 0).all())
        assert bool((sb[:, 1:] == sigmas[i]).all())


def test_cfg_scale_one_equals_conditional_and_guidance_formula():
    x0_v, eps_v, x0_a, eps_a = _data(4)
    sigmas = inference_sigmas(16)
    cond = _straight_field(x0_v, x0_a)

    def uncond_never(*_):
        raise AssertionError("the unconditional branch is not evaluated at scale 1")

    ref = ode_sample(cond, eps_v, eps_a, sigmas, blocks=BLOCKS)
    out = ode_sample(cond, eps_v, eps_a, sigmas, blocks=BLOCKS, cfg_scale=1.0, uncond_fn=uncond_never)
    assert torch.equal(ref[0], out[0]) and torch.equal(ref[1], out[1])

    cv, ca, uv, ua = torch.randn(4, 1).unbind(0)
    total = float(sigmas[-1] - sigmas[0])

    def c_fn(video, action, _):
        return torch.full_like(video, cv.item()), torch.full_like(action, ca.item())

    def u_fn(video, action, _):
        return torch.full_like(video, uv.item()), torch.full_like(action, ua.item())

    s = 5.0
    v, a = ode_sample(c_fn, eps_v, eps_a, sigmas, blocks=BLOCKS, cfg_scale=s, uncond_fn=u_fn)
    torch.testing.assert_close(v, eps_v + total * (uv + s * (cv - uv)), atol=1e-5, rtol=0)
    torch.testing.assert_close(a, eps_a + total * ca, atol=1e-5, rtol=0)  # action branch unguided
    _, a2 = ode_sample(c_fn, eps_v, eps_a, sigmas, blocks=BLOCKS, cfg_scale=s, uncond_fn=u_fn, guide_action=True)
    torch.testing.assert_close(a2, eps_a + total * (ua + s * (ca - ua)), atol=1e-5, rtol=0)
    with pytest.raises(ValueError):
        ode_sample(c_fn, eps_v, eps_a, sigmas, blocks=BLOCKS, cfg_scale=s)


# --- reverse SDE -------------------------------------------------------------------------------

def test_sde_log_prob_matches_torch_normal_and_hand_value():
    g = torch.Generator().manual_seed(7)
    mean = torch.randn(3, 4, 5, generator=g)
    std = torch.rand(3, 4, 5, generator=g) + 0.2
    x = torch.randn(3, 4, 5, generator=g)
    ref = torch.distributions.Normal(mean, std).log_prob(x)
    torch.testing.assert_close(sde_log_prob(x, mean, std, (1, 2)), ref.sum((1, 2)))
    torch.testing.assert_close(sde_log_prob(x, mean, std, (1, 2), "mean"), ref.mean((1, 2)))
    torch.testing.assert_close(sde_log_prob(x, mean, torch.tensor(0.7)),
                               torch.distributions.Normal(mean, 0.7).log_prob(x).sum((1, 2)))
    hand = sde_log_prob(torch.tensor([[1.0]]), torch.tensor([[0.0]]), torch.tensor(2.0))
    assert hand.item() == pytest.approx(-1 / 8 - math.log(2) - 0.5 * math.log(2 * math.pi), abs=1e-6)
    with pytest.raises(ValueError):
        sde_log_prob(x, mean, torch.tensor(0.0))


def test_sde_step_hand_value_and_decomposition():
    x, v = torch.tensor([1.0]), torch.tensor([0.5])
    x_next, mean, std = sde_step(x, v, 0.5, 0.25, 1.0, torch.tensor([2.0]))
    # x0_hat = 0.75, score = -(1 - 0.5 * 0.75) / 0.25 = -2.5, mean = 1 - 0.125 - 0.3125
    assert mean.item() == pytest.approx(0.5625)
    assert std.item() == pytest.approx(0.5)
    assert x_next.item() == pytest.approx(0.5625 + 0.5 * 2.0)
    # general identity: mean = (1 - s') x0_hat + (s' + eta^2 (s' - s) / (2 s)) eps_hat
    g = torch.Generator().manual_seed(8)
    x, v = torch.randn(4, 6, generator=g), torch.randn(4, 6, generator=g)
    for s, s2, eta in [(0.9, 0.7, 0.7), (0.2498, 0.0, 0.7), (0.6, 0.5, 0.2)]:
        mean, std = sde_mean_std(x, v, s, s2, eta)
        x0 = x - s * v
        e = (x - (1 - s) * x0) / s
        torch.testing.assert_close(mean, (1 - s2) * x0 + (s2 + eta ** 2 * (s2 - s) / (2 * s)) * e)
        assert std.item() == pytest.approx(eta * math.sqrt(s - s2))
    with pytest.raises(ValueError):
        sde_mean_std(x, v, 0.5, 0.5, 0.7)


def test_sde_eta_zero_mean_is_the_euler_step():
    g = torch.Generator().manual_seed(9)
    x, v = torch.randn(2, 3, generator=g), torch.randn(2, 3, generator=g)
    sig = inference_sigmas(16)
    for i in (0, 7, 15):
        s, s2 = float(sig[i]), float(sig[i + 1])
        x_next, mean, std = sde_step(x, v, s, s2, 0.0, torch.randn(2, 3, generator=g))
        torch.testing.assert_close(mean, x + (s2 - s) * v)
        torch.testing.assert_close(x_next, mean)
        assert std.item() == 0.0


def _tiny_policy(scale=1.0):
    """A nonlinear deterministic velocity field, so the trajectory depends on every earlier noise."""
    g = torch.Generator().manual_seed(11)
    a_v = torch.randn(C, C, generator=g) * 0.3
    a_a = torch.randn(WIDTH, WIDTH, generator=g) * 0.3

    def fn(video, action, sigma_blocks):
        sv = video_frame_values(sigma_blocks, FPB, F0)[:, None, :, None, None]
        vv = torch.tanh(torch.einsum("dc,bcthw->bdthw", a_v, video)) * scale + sv * 0.1
        sa = action_token_values(sigma_blocks, APB)[:, :, None]
        va = torch.tanh(action @ a_a) * scale - sa * 0.2
        return vv, va

    return fn


def test_joint_sde_step_densities_and_padded_dims():
    g = torch.Generator().manual_seed(12)
    x_v, x_a = torch.randn(B, C, T_LAT, H, W, generator=g), torch.randn(B, BLOCKS * APB, WIDTH, generator=g)
    v_v, v_a = torch.randn_like(x_v), torch.randn_like(x_a)
    n_v, n_a = torch.randn(x_v.shape, generator=g), torch.randn(x_a.shape, generator=g)
    s, s2 = 0.6, 0.45
    t = joint_sde_step(x_v, x_a, v_v, v_a, s, s2, eta_video=0.7, eta_action=0.2, noise_video=n_v,
                       noise_action=n_a, blocks=BLOCKS, action_dims=DIMS, block0_frames=F0)
    # block zero held clean, the rest follow mean + std * noise with separate etas
    assert torch.equal(t.video_next[:, :, :F0], x_v[:, :, :F0])
    mv, sv = sde_mean_std(x_v, v_v, s, s2, 0.7)
    ma, sa = sde_mean_std(x_a, v_a, s, s2, 0.2)
    torch.testing.assert_close(t.video_next[:, :, F0:], (mv + sv * n_v)[:, :, F0:])
    torch.testing.assert_close(t.action_next, ma + sa * n_a)
    assert sv.item() == pytest.approx(0.7 * math.sqrt(0.15)) and sa.item() == pytest.approx(0.2 * math.sqrt(0.15))
    # independent Gaussian log-densities
    ref_v = torch.distributions.Normal(mv[:, :, F0:], sv).log_prob(t.video_next[:, :, F0:]).sum((1, 2, 3, 4))
    torch.testing.assert_close(t.logp_video, ref_v)
    chunks = torch.distributions.Normal(ma, sa).log_prob(t.action_next).reshape(B, BLOCKS, APB, WIDTH)
    torch.testing.assert_close(t.logp_action, chunks[..., :DIMS].sum((2, 3)))
    assert t.logp_action.shape == (B, BLOCKS)
    # padded dims do not enter the action density; a real dim of chunk 1 moves only chunk 1
    padded = t.action_next.clone()
    padded[..., DIMS:] += 3.0
    _, lp = joint_log_prob(t.video_next, t.video_mean, t.video_std, padded, t.action_mean, t.action_std,
                           blocks=BLOCKS, action_dims=DIMS, block0_frames=F0)
    torch.testing.assert_close(lp, t.logp_action)
    real = t.action_next.clone()
    real[:, APB, 0] += 0.5
    _, lp = joint_log_prob(t.video_next, t.video_mean, t.video_std, real, t.action_mean, t.action_std,
                           blocks=BLOCKS, action_dims=DIMS, block0_frames=F0)
    torch.testing.assert_close(lp[:, 0], t.logp_action[:, 0])
    assert bool((lp[:, 1] != t.logp_action[:, 1]).all())
    with pytest.raises(UserError):
        joint_sde_step(x_v, x_a, v_v, v_a, s, s2, eta_video=0.0, eta_action=0.2, noise_video=n_v,
                       noise_action=n_a, blocks=BLOCKS)


def test_counterfactual_branches_share_noise_until_the_intervention():
    fn = _tiny_policy()
    sigmas = inference_sigmas(16)
    g = torch.Generator().manual_seed(13)
    video0 = torch.randn(B, C, T_LAT, H, W, generator=g)
    action0 = torch.randn(B, BLOCKS * APB, WIDTH, generator=g)
    block0 = torch.randn(B, C, F0, H, W, generator=g)
    noises = draw_sde_noises(16, video0.shape, action0.shape, g)
    branch = (torch.randn(video0.shape, generator=g), torch.randn(action0.shape, generator=g))
    kw = dict(blocks=BLOCKS, eta_video=0.7, eta_action=0.2, action_dims=DIMS, video_block0=block0)
    base = sde_sample(fn, video0, action0, sigmas, noises, **kw)
    tau = 6
    cf = sde_sample(fn, video0, action0, sigmas, noises, intervene_at=tau, branch_noise=branch, **kw)
    assert len(base.transitions) == 16 and [t.index for t in cf.transitions] == list(range(16))
    for i in range(16):
        b, c = base.transition(i), cf.transition(i)
        if i <= tau:
            assert torch.equal(b.video_x, c.video_x) and torch.equal(b.action_x, c.action_x)
            assert torch.equal(b.video_mean, c.video_mean) and torch.equal(b.action_mean, c.action_mean)
            assert torch.equal(b.logp_video, c.logp_video) == (i < tau)
        if i < tau:
            assert torch.equal(b.video_next, c.video_next) and torch.equal(b.action_next, c.action_next)
        else:
            assert not torch.equal(b.video_next[:, :, F0:], c.video_next[:, :, F0:])
            assert not torch.equal(b.action_next, c.action_next)
    assert not torch.equal(base.video, cf.video) and not torch.equal(base.action, cf.action)
    assert torch.equal(base.video[:, :, :F0], block0) and torch.equal(cf.video[:, :, :F0], block0)
    # injecting the shared noise itself reproduces the base trajectory bit for bit
    same = sde_sample(fn, video0, action0, sigmas, noises, intervene_at=tau, branch_noise=noises[tau], **kw)
    assert torch.equal(same.video, base.video) and torch.equal(same.action, base.action)
    # the last transition is stochastic: std = eta sqrt(sigma_15)
    last = base.transition(15)
    assert last.sigma_next == 0.0
    assert last.video_std.item() == pytest.approx(0.7 * math.sqrt(float(sigmas[15])), rel=1e-6)
    assert bool(torch.isfinite(last.logp_video).all()) and bool(torch.isfinite(last.logp_action).all())
    # recording can be restricted to the transitions Stage III replays
    only = sde_sample(fn, video0, action0, sigmas, noises, record=[tau], **kw)
    assert [t.index for t in only.transitions] == [tau] and torch.equal(only.video, base.video)
    with pytest.raises(ValueError):
        sde_sample(fn, video0, action0, sigmas, noises[:-1], **kw)


@pytest.mark.parametrize("guide_action", [False, True])
def test_replay_log_prob_matches_record_and_carries_gradients(guide_action):
    sigmas = inference_sigmas(16)
    g = torch.Generator().manual_seed(14)
    video0 = torch.randn(B, C, T_LAT, H, W, generator=g)
    action0 = torch.randn(B, BLOCKS * APB, WIDTH, generator=g)
    noises = draw_sde_noises(16, video0.shape, action0.shape, g)
    fn = _tiny_policy()
    kw = dict(blocks=BLOCKS, eta_video=0.7, eta_action=0.2, action_dims=DIMS, guide_action=guide_action)

    def uncond(video, action, sb):
        return torch.zeros_like(video), torch.zeros_like(action)

    with torch.no_grad():
        traj = sde_sample(fn, video0, action0, sigmas, noises, cfg_scale=3.0, uncond_fn=uncond,
                          video_block0=video0[:, :, :F0], **kw)
    for i in (0, 10, 15):
        t = traj.transition(i)
        lv, la = replay_log_prob(fn, t, cfg_scale=3.0, uncond_fn=uncond, **kw)
        torch.testing.assert_close(lv, t.logp_video, rtol=1e-5, atol=1e-4)
        torch.testing.assert_close(la, t.logp_action, rtol=1e-5, atol=1e-4)
        # the action density depends on whether the action branch is guided, the visual one does not
        lv_other, la_other = replay_log_prob(fn, t, cfg_scale=3.0, uncond_fn=uncond, **{**kw, "guide_action": not guide_action})
        torch.testing.assert_close(lv_other, lv, rtol=0, atol=0)
        assert not torch.allclose(la_other, la, rtol=1e-3, atol=1e-3)
    theta = torch.tensor(1.0, requires_grad=True)

    def param_fn(video, action, sb):
        vv, va = fn(video, action, sb)
        return vv * theta, va * theta

    lv, la = replay_log_prob(param_fn, traj.transition(13), cfg_scale=3.0, uncond_fn=uncond, **kw)
    (lv.sum() + la.sum()).backward()
    assert theta.grad is not None and torch.isfinite(theta.grad) and theta.grad.item() != 0.0


def test_low_precision_latents_keep_float32_sigmas_and_densities():
    from wnm3d_cli.flow import sigma_blocks_at

    sb = sigma_blocks_at(0.9998, 2, BLOCKS, hold_block0=True, dtype=torch.bfloat16)
    assert sb.dtype == torch.float32 and sb[0, 1].item() == pytest.approx(0.9998) and sb[0, 0].item() == 0.0
    x = torch.randn(2, 8).to(torch.bfloat16)
    lp = sde_log_prob(x, torch.zeros_like(x), torch.tensor(0.5))
    assert lp.dtype == torch.float32
    torch.testing.assert_close(lp, torch.distributions.Normal(0.0, 0.5).log_prob(x.float()).sum(1))
