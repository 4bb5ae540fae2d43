"""Visual base reward: the quality score's terms and every degradation rule, on synthetic videos."""

import math

import numpy as np
import pytest
from scipy import ndimage

from wnm3d_cli.errors import UserError
from wnm3d_cli.recipe import Recipe, VisualRewardConfig
from wnm3d_cli.rewards import RewardRecord, visual_reward
from wnm3d_cli.rewards.visual import avg_pool2, charbonnier, degradation, evaluation_frames, pyramid_ssim, ssim, visual_quality

CFG = VisualRewardConfig()
EPS = 1e-3


def texture(h=64, w=200, seed=0):
    rng = np.random.default_rng(seed)
    t = ndimage.gaussian_filter(rng.normal(size=(h, w, 3)), sigma=(2.0, 2.0, 0))
    t = (t - t.min()) / (t.max() - t.min())
    return 0.15 + 0.7 * t


def moving_video(frames=8, shift=3, seed=0):
    """(frames + 1) views sliding over a texture: index 0 is the prefix, 1.. the future."""
    tex = texture(seed=seed)
    return np.stack([tex[:, i * shift:i * shift + 128] for i in range(frames + 1)])


VIDEO = moving_video()
PREFIX, GT = VIDEO[0], VIDEO[1:]


def score(pred, gt=GT, prefix=PREFIX):
    return visual_quality(pred, gt, prefix, CFG)


def test_a_perfect_prediction():
    s = score(GT.copy())
    assert s.ssim == pytest.approx(1.0)
    assert s.charb == pytest.approx(EPS) and s.temp == pytest.approx(EPS)
    assert s.quality == pytest.approx(0.60 + 0.25 * (1 - EPS) + 0.15 * (1 - EPS))
    assert s.degradation.factor == 1.0 and s.reward == pytest.approx(s.quality)


def test_constant_offset_charbonnier_and_temporal_terms():
    s = score(GT + 0.05)
    assert s.charb == pytest.approx(math.sqrt(0.05**2 + EPS**2))
    assert s.temp == pytest.approx(EPS)  # the temporal differences are unchanged
    assert s.ssim < 1.0 and s.degradation.factor == 1.0


def test_charbonnier_is_clipped_to_one():
    assert charbonnier(np.ones(10), np.zeros(10), EPS) == 1.0  # sqrt(1 + eps^2) > 1
    assert charbonnier(np.full(4, 0.3), np.zeros(4), EPS) == pytest.approx(math.sqrt(0.09 + EPS**2))


def test_ssim_of_uniform_images_is_the_luminance_term():
    a = np.full((1, 16, 16, 3), 0.5)
    b = np.full((1, 16, 16, 3), 0.6)
    c1 = 0.01**2
    assert ssim(a, b, CFG)[0] == pytest.approx((2 * 0.5 * 0.6 + c1) / (0.5**2 + 0.6**2 + c1))


def test_pyramid_is_an_arithmetic_mean_over_four_scales_from_64x128():
    pred = np.clip(GT + np.random.default_rng(1).normal(0, 0.05, GT.shape), 0, 1)
    per_scale, a, b = [], pred, GT
    for m in range(4):
        if m:
            a, b = avg_pool2(a), avg_pool2(b)
        per_scale.append(ssim(a, b, CFG).mean())
    assert a.shape[1:3] == (8, 16)
    assert pyramid_ssim(pred, GT, CFG) == pytest.approx(np.mean(per_scale))
    assert pyramid_ssim(pred, GT, CFG) != pytest.approx(np.prod(per_scale))


def test_frames_are_resized_to_64x128_and_uint8_equals_float():
    big = np.repeat(np.repeat(GT, 2, axis=1), 2, axis=2)  # 128 x 256
    assert evaluation_frames(big, CFG).shape == GT.shape
    assert score(big).ssim > 0.97
    as_uint8 = np.round(GT * 255).astype(np.uint8)
    assert score(as_uint8, gt=as_uint8).quality == pytest.approx(score(as_uint8 / 255.0, gt=as_uint8).quality)


def test_invalid_predictions_score_zero():
    nan = GT.copy()
    nan[0, 0, 0, 0] = np.nan
    assert score(nan).degradation.reasons == ("non-finite",) and score(nan).reward == 0.0
    out = GT.copy()
    flat = out.reshape(-1)
    flat[: int(0.02 * flat.size)] = 1.5  # 2% of the values above 1
    assert score(out).degradation.reasons == ("out-of-range",)
    flat[: int(0.02 * flat.size)] = GT.reshape(-1)[: int(0.02 * flat.size)]
    flat[: int(0.005 * flat.size)] = 1.5  # 0.5% is tolerated (and clipped)
    assert score(out).degradation.factor > 0
    flat_grey = np.full_like(GT, 0.5)
    assert score(flat_grey).degradation.reasons == ("low-variance",)


def test_frozen_video_is_capped_at_a_tenth():
    frozen = np.repeat(GT[:1], len(GT), axis=0)
    d = score(frozen).degradation
    assert d.factor == pytest.approx(0.10) and "frozen" in d.reasons
    # a static ground truth (M_GT < 0.01) makes a static prediction legitimate
    still = np.repeat(GT[:1], len(GT), axis=0)
    assert score(still, gt=still, prefix=None).degradation.factor == 1.0


def test_copied_prefix_is_capped_at_a_tenth():
    rng = np.random.default_rng(2)
    copy = PREFIX[None] + rng.uniform(-0.015, 0.015, GT.shape)  # changes each frame, so it is not frozen
    d = score(copy).degradation
    assert d.reasons == ("prefix-copy",) and d.factor == pytest.approx(0.10)


def test_low_contrast_exposure_saturation_flicker_and_motion_are_capped_at_a_quarter():
    cases = {
        "low-contrast": 0.5 + (GT - 0.5) * 0.15,
        "exposure": np.where(GT > 0.5, 1.0, 0.95),  # mean 0.975
        "saturation": np.where(GT > 0.5, 1.0, 0.0),
        "flicker": GT + np.where(np.arange(len(GT)) == 4, 0.1, 0.0)[:, None, None, None],
        "excessive-motion": np.stack([np.where(texture(seed=10 + i)[:, :128] > 0.5, 0.9, 0.1) for i in range(len(GT))]),
    }
    for reason, pred in cases.items():
        d = score(pred).degradation
        assert reason in d.reasons and d.factor == pytest.approx(0.25), (reason, d)


def test_the_smallest_cap_wins():
    frozen_dark = np.repeat((0.5 + (GT[:1] - 0.5) * 0.15), len(GT), axis=0)  # frozen and low contrast
    d = score(frozen_dark).degradation
    assert {"frozen", "low-contrast"} <= set(d.reasons) and d.factor == pytest.approx(0.10)


def test_degradation_thresholds_come_from_the_recipe():
    loose = VisualRewardConfig(low_std=0.0)
    pred = evaluation_frames(0.5 + (GT - 0.5) * 0.15, CFG)
    assert degradation(pred, pred, GT, PREFIX, loose).factor == 1.0


def test_record_level_reward_and_missing_fields():
    u8 = np.round(VIDEO * 255).astype(np.uint8)
    rec = RewardRecord(pose=np.zeros(3), goal=np.ones(2), expert_actions=np.zeros((32, 3)),
                       expert_positions=np.zeros((33, 2)), route=np.zeros((2, 2)), current_frame=u8[0],
                       future_frames=u8[1:])
    assert visual_reward(u8[1:], rec, Recipe()).reward == pytest.approx(0.9996)
    bare = RewardRecord(pose=np.zeros(3), goal=np.ones(2), expert_actions=np.zeros((32, 3)),
                        expert_positions=np.zeros((33, 2)), route=np.zeros((2, 2)))
    with pytest.raises(UserError, match="lacks field 'future_frames' needed by the visual reward"):
        visual_reward(u8[1:], bare, Recipe())
    with pytest.raises(ValueError, match="predicted future frames"):
        visual_quality(u8[1:4], u8[1:], u8[0], CFG)
