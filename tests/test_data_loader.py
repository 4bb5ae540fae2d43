"""The training-sample construction of paper Sec. 3.1 / Appendix A on hand-built trajectories."""

import math

import numpy as np
import pytest

from wnm3d_cli.data.loader import SampleSpec, build_sample, future_indices, history_indices, sample_time
from wnm3d_cli.data.normalize import ActionNormalizer, action_statistics
from wnm3d_cli.errors import UserError


def test_history_is_evenly_spaced_over_the_inclusive_interval():
    assert history_indices(10, 5).tolist() == [0, 2, 5, 8, 10]
    assert history_indices(0, 3).tolist() == [0, 0, 0]
    assert history_indices(2, 5).tolist() == [0, 0, 1, 2, 2]
    idx = history_indices(40, 33)
    assert idx[0] == 0 and idx[-1] == 40 and np.all(np.diff(idx) >= 1)


def test_future_holds_the_final_frame_past_the_end():
    assert future_indices(3, 4, 6).tolist() == [4, 5, 5, 5]
    assert future_indices(5, 3, 6).tolist() == [5, 5, 5]


NORM = ActionNormalizer(q01=(-1.0, -2.0, -0.5), q99=(1.0, 2.0, 0.5), scale=4.0, width=8)


def test_actions_on_a_straight_route_in_the_anchor_frame():
    # heading +y: the local frame's forward axis is world +y
    poses = np.array([[1.0, 1.0 + 0.25 * j, math.pi / 2] for j in range(5)])
    s = build_sample(poses, 1, SampleSpec(history=3, horizon=6, normalizer=NORM))
    expected = np.array([[0.25, 0, 0]] * 3 + [[0, 0, 0]] * 3)
    np.testing.assert_allclose(s["actions_raw"], expected, atol=1e-6)
    assert s["history_index"].tolist() == [0, 0, 1]
    assert s["current_index"] == 1
    assert s["future_index"].tolist() == [2, 3, 4, 4, 4, 4]
    # x4 then quantile-normalised: dx 0.25 -> 1.0 -> +1; zero motion -> (0 - q01)/(range) * 2 - 1
    np.testing.assert_allclose(s["actions"][0, :3], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(s["actions"][5, :3], [0.0, 0.0, 0.0], atol=1e-6)
    assert s["actions"].shape == (6, 8) and np.all(s["actions"][:, 3:] == 0)
    assert s["action_mask"].tolist() == [1, 1, 1, 0, 0, 0, 0, 0]


def test_turn_increments_stay_in_the_one_anchor_frame():
    poses = np.array([[0, 0, 0], [0.25, 0, 0], [0.25, 0.25, math.pi / 2], [0.25, 0.5, math.pi / 2]], dtype=float)
    s = build_sample(poses, 0, SampleSpec(history=2, horizon=4, normalizer=NORM))
    np.testing.assert_allclose(
        s["actions_raw"], [[0.25, 0, 0], [0, 0.25, math.pi / 2], [0, 0.25, 0], [0, 0, 0]], atol=1e-6
    )
    # anchored at the turned pose, forward is world +y
    s = build_sample(poses, 2, SampleSpec(history=2, horizon=2, normalizer=NORM))
    np.testing.assert_allclose(s["actions_raw"], [[0.25, 0, 0], [0, 0, 0]], atol=1e-6)


def test_yaw_increments_wrap():
    poses = np.array([[0, 0, math.pi - 0.1], [0, 0.25, -math.pi + 0.1]])
    s = build_sample(poses, 0, SampleSpec(history=1, horizon=1, normalizer=NORM))
    assert s["actions_raw"][0, 2] == pytest.approx(0.2, abs=1e-6)


def test_replanning_time_outside_the_trajectory_is_refused():
    with pytest.raises(IndexError):
        build_sample(np.zeros((3, 3)), 3, SampleSpec(1, 1, NORM))


def test_normalizer_round_trip_and_paper_inverse():
    a = np.array([[0.1, -0.2, 0.05], [0.0, 0.0, 0.0]])
    back = NORM.denormalize(NORM.normalize(a))
    np.testing.assert_allclose(back, a, atol=1e-6)
    # eq. app_action_denormalization by hand: a = ((ahat + 1) / 2 * (q99 - q01) + q01) / 4
    ahat = np.array([0.5, -0.5, 0.0])
    np.testing.assert_allclose(NORM.denormalize(ahat), [((1.5 / 2) * 2 - 1) / 4, ((0.5 / 2) * 4 - 2) / 4, 0.0])


def test_normalizer_clips_outliers_to_the_unit_interval():
    out = NORM.normalize(np.array([[10.0, -10.0, 0.0]]))
    assert out[0, 0] == 1.0 and out[0, 1] == -1.0


def test_action_statistics_quantiles():
    a = np.stack([np.linspace(0, 1, 101)] * 3, axis=1)
    stats = action_statistics(a)
    np.testing.assert_allclose(stats["q01"], [0.01] * 3)
    np.testing.assert_allclose(stats["q99"], [0.99] * 3)
    with pytest.raises(UserError):
        action_statistics(np.zeros((0, 3)))


def test_sample_time_is_reproducible_and_varies_with_epoch():
    draws = [sample_time(0, e, 7, 50) for e in range(20)]
    assert draws == [sample_time(0, e, 7, 50) for e in range(20)]
    assert len(set(draws)) > 5 and all(0 <= d < 50 for d in draws)


# ---- STOP-aware samples (sft.stop_region_m, sft.stop_fraction; issue 22) --------------------------

STRAIGHT = np.array([[0.25 * j, 0.0, 0.0] for j in range(9)])  # 2 m along +x, 0.25 m a frame


def test_remaining_route_and_the_goal_region_by_hand():
    from wnm3d_cli.data.loader import goal_region_start, remaining_route

    np.testing.assert_allclose(remaining_route(STRAIGHT), [2.0, 1.75, 1.5, 1.25, 1.0, 0.75, 0.5, 0.25, 0.0])
    assert goal_region_start(STRAIGHT, 0.5) == 6  # 0.5 m left at frame 6: inside (<=)
    assert goal_region_start(STRAIGHT, 0.6) == 6
    assert goal_region_start(STRAIGHT, 0.0) == 9  # off: no frame
    assert goal_region_start(STRAIGHT, 5.0) == 0
    turn = np.array([[0, 0, 0], [0, 0, 0.5], [0.25, 0, 0.5]])  # an in-place turn moves nothing
    np.testing.assert_allclose(remaining_route(turn), [0.25, 0.25, 0.0])


def test_a_goal_region_state_gets_zero_motion_and_a_static_future():
    spec = SampleSpec(history=2, horizon=4, normalizer=NORM, stop_region_m=0.5)
    inside = build_sample(STRAIGHT, 6, spec)
    assert inside["goal_region"] and inside["future_index"].tolist() == [6, 6, 6, 6]
    np.testing.assert_array_equal(inside["actions_raw"], np.zeros((4, 3)))
    np.testing.assert_allclose(inside["actions"][:, :3], NORM.normalize(np.zeros((4, 3)))[:, :3])
    # outside the region the sample is the paper's, bit for bit
    outside, plain = build_sample(STRAIGHT, 5, spec), build_sample(STRAIGHT, 5, SampleSpec(2, 4, NORM))
    assert not outside["goal_region"]
    for key in ("future_index", "actions_raw", "actions", "history_index"):
        np.testing.assert_array_equal(outside[key], plain[key])
    np.testing.assert_allclose(outside["actions_raw"][:, 0], [0.25, 0.25, 0.25, 0.0])
    # the last frame's target is the same with the region off: the padding is a STOP already
    last, off = build_sample(STRAIGHT, 8, spec), build_sample(STRAIGHT, 8, SampleSpec(2, 4, NORM))
    np.testing.assert_array_equal(last["future_index"], off["future_index"])
    np.testing.assert_array_equal(last["actions_raw"], off["actions_raw"])


def test_stop_fraction_draws_the_region_that_often_and_stays_deterministic():
    # without a fraction the draw is the uniform one of before
    assert [sample_time(3, e, 11, 40, 30, 0.0) for e in range(5)] == [sample_time(3, e, 11, 40) for e in range(5)]
    draws = np.array([sample_time(0, 0, ep, 40, 30, 0.25) for ep in range(4000)])
    assert draws.min() >= 0 and draws.max() < 40
    # P(region) = 0.25 + 0.75 * 10/40 = 0.4375; 4,000 draws: standard error 0.008
    assert abs(np.mean(draws >= 30) - 0.4375) < 0.03
    assert draws.tolist() == [sample_time(0, 0, ep, 40, 30, 0.25) for ep in range(4000)]


def test_stop_label_share_counts_what_training_draws():
    from types import SimpleNamespace

    from wnm3d_cli.data.loader import TrajectorySamples, stop_label_share
    from wnm3d_cli.recipe import EvalConfig

    class _Reader:  # a 9-frame straight route (episode 0) and a 3-frame one (episode 1)
        poses_by = {0: STRAIGHT, 1: STRAIGHT[:3]}
        episodes = SimpleNamespace(column=lambda name: SimpleNamespace(
            to_pylist=lambda: {"num_frames": [9, 3], "instruction": ["a", "b"]}[name]))

        def episode_indices(self):
            return [0, 1]

        def poses(self, e):
            return self.poses_by[e]

    cfg = EvalConfig()  # STOP: the first 8 actions translate less than 0.15 m
    for region, fraction in ((0.0, 0.0), (1.0, 0.0), (1.0, 0.5)):
        ds = TrajectorySamples(_Reader(), SampleSpec(2, 32, NORM, region, fraction), seed=4)
        times = [[ds.time_at(i, e) for i in range(2)] for e in range(6)]
        # by hand: a STOP target is the last frame, or (with the region) 1 m or less of route left
        left = {0: 2.0 - 0.25 * np.arange(9), 1: 0.5 - 0.25 * np.arange(3)}
        stops = sum(bool(left[i][t] == 0 or left[i][t] <= region) for row in times for i, t in enumerate(row))
        assert stop_label_share([ds], 6, cfg) == {"samples": 12, "stop": stops, "share": stops / 12}
