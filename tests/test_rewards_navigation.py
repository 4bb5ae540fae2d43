"""Navigation reward and the collision-aware plan rollout against hand-computed cases.

The scenes are hand-made open rooms, so geodesic distances equal Euclidean ones and every term
can be worked out on paper (paper defaults: Recipe()).
"""

import math

import numpy as np
import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.recipe import Recipe
from wnm3d_cli.rewards import RewardRecord, navigation_reward, rollout_plan
from wnm3d_cli.rewards.navigation import deadzone, nearest_tangents, polyline_distance, step_headings
from wnm3d_cli.sim.scene import Scene

RES = 0.05
R = Recipe()
DZ = math.radians(15.0)
_KEEP = []


def room(rows=160, cols=320, blocks=(), name="open"):
    """A walled rectangle (rows x cols pixels) with optional blocked boxes (x0, y0, x1, y1) in metres."""
    occ = np.zeros((rows, cols), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    for x0, y0, x1, y1 in blocks:
        occ[int(y0 / RES):int(y1 / RES), int(x0 / RES):int(x1 / RES)] = True
    scene = Scene.from_occupancy(occ, name, RES)
    _KEEP.append(scene)
    return scene


OPEN = room()
FORWARD = np.tile([0.25, 0.0, 0.0], (32, 1))


def record(pose=(6.0, 4.0, 0.0), goal=(14.0, 4.0), expert=FORWARD, route=None, scene=OPEN):
    from wnm3d_cli.sim.geometry import integrate_actions

    positions = integrate_actions(pose, expert)[:, :2]
    if route is None:
        route = np.array([pose[:2], goal], dtype=float)
    return RewardRecord(pose=np.array(pose), goal=np.array(goal), expert_actions=expert, expert_positions=positions,
                        route=route, scene_id=scene.scene_id, map_hash=scene.map_hash)


def phi(d):
    return math.exp(-d / 0.75)


def test_straight_route_followed_exactly():
    nav = navigation_reward(FORWARD, record(), OPEN, R)
    t = nav.terms
    assert nav.valid.all()
    # goal at 8 m, r_g = 1.5: position 26 (x = 12.5) is the first inside -> entry in chunk 4 (index 3)
    assert nav.scored.tolist() == [[0, 8], [8, 16], [16, 24], [24, 26]]
    assert t["progress"] == pytest.approx([1, 1, 1, 1])
    assert t["length"] == pytest.approx([1, 1, 1, 1])
    assert t["entry"].tolist() == [0, 0, 0, 1]
    for c, (ds, de) in enumerate([(8, 6), (6, 4), (4, 2), (2, 1.5)]):
        assert t["goal"][c] == pytest.approx(phi(de) - phi(ds), abs=1e-6)
    for k in ("collision", "route", "backward", "yaw_path", "yaw_rate", "yaw_gross"):
        assert not t[k].any(), k
    assert nav.reward[0] == pytest.approx(0.70 + 0.15 + 0.15 * (phi(6) - phi(8)), abs=1e-6)
    assert nav.reward[3] == 1.0  # 0.70 + 0.15 + 0.15 G + 0.15 entry, clipped


def test_backward_motion_route_deviation_and_masking_after_collision():
    nav = navigation_reward(-FORWARD, record(), OPEN, R)
    t = nav.terms
    assert t["progress"][0] == pytest.approx(-1.0)  # (8 - 10) / max(2, 0.5), clipped
    assert t["backward"][0] == pytest.approx(1.0)
    # points x = 5.75 .. 4.0 lie 0.25 .. 2.0 m behind the route's start
    over = np.maximum(np.arange(1, 9) * 0.25 - 0.75, 0.0)
    assert t["route"][0] == pytest.approx(math.sqrt(np.mean(over**2)) / 1.5)
    expected = -0.70 + 0.15 + 0.15 * (phi(10) - phi(8)) - 0.35 * t["route"][0] - 0.30
    assert nav.unclipped[0] == pytest.approx(expected, abs=1e-6)
    assert nav.reward[0] == -1.0
    # chunk 3 runs from x = 2 to 0 through the 2-px dilated outer wall: penalised there, masked after
    assert t["collision"].tolist() == [0, 0, 1, 0]
    assert nav.valid.tolist() == [True, True, True, False] and nav.reward[3] == 0.0


def test_collision_in_the_first_chunk_is_clipped_on_execution_and_masks_the_rest():
    scene = room(blocks=[(7.0, 3.5, 7.5, 4.5)], name="pillar")
    rec = record(scene=scene)
    ro = rollout_plan(scene, rec.pose, FORWARD, rec.goal, R)
    assert ro.collision_chunk == 0 and ro.hits[:8].any()
    # the raw plan passes through the pillar, the executed chunk stops at its 4-px margin (x = 6.8)
    assert ro.raw[8, 0] == pytest.approx(8.0)
    assert ro.positions[8, 0] == pytest.approx(6.8, abs=1e-3) and ro.first_chunk.collisions > 0
    assert ro.positions[9, 0] == pytest.approx(ro.positions[8, 0] + 0.25)  # later chunks continue from there
    nav = navigation_reward(FORWARD, rec, scene, R, rollout=ro)
    assert nav.terms["collision"].tolist() == [1, 0, 0, 0]
    assert nav.valid.tolist() == [True, False, False, False]
    assert nav.terms["length"][0] == pytest.approx(1.0)  # L_pred counts the actions as predicted
    assert 0.0 < nav.terms["progress"][0] < 0.5  # only 0.8 m of the 2 m was gained (around the pillar)
    assert not nav.reward[1:].any()


def test_soft_clearance_is_diagnostic_only():
    scene = room(blocks=[(7.0, 4.3, 7.5, 5.0)], name="near")  # 0.3 m beside the path
    ro = rollout_plan(scene, (6.0, 4.0, 0.0), FORWARD, (14.0, 4.0), R)
    assert ro.clearance_hits.any() and not ro.hits.any()


def test_turn_followed_with_matching_yaw_has_no_yaw_penalty_and_crabbing_does():
    # 4 steps along +x, then a 90-degree left turn and 28 steps along +y
    steps = np.array([[0.25, 0.0]] * 4 + [[0.0, 0.25]] * 28)
    turning = np.column_stack([steps, np.zeros(32)])
    turning[3, 2] = math.pi / 2  # the yaw turns during the step before the path does
    rec = record(pose=(4.0, 1.0, 0.0), goal=(5.0, 7.5), expert=turning, route=np.array([[4, 1], [5, 1], [5, 7.5]]),
                 scene=room(rows=200, cols=200, name="turn"))
    scene = _KEEP[-1]
    nav = navigation_reward(turning, rec, scene, R)
    for k in ("yaw_path", "yaw_rate", "yaw_gross", "backward", "route"):
        assert nav.terms[k][0] == pytest.approx(0.0, abs=1e-12), k
    crab = turning.copy()
    crab[:, 2] = 0.0
    nav = navigation_reward(crab, rec, scene, R)
    err = 0.5 * (1 - math.cos(math.pi / 2 - DZ))
    assert nav.terms["yaw_path"][0] == pytest.approx(4 / 8 * err)  # steps 4..7 head 90 deg off the yaw
    assert nav.terms["yaw_rate"][0] == pytest.approx(1 / 8 * err)  # step 3: no yaw change, path turns 90 deg
    assert nav.terms["yaw_gross"][0] == pytest.approx(0.0, abs=1e-12)  # exactly 90 deg is the threshold


def test_yaw_drift_on_a_straight_path():
    acts = FORWARD.copy()
    acts[:, 2] = 0.1
    nav = navigation_reward(acts, record(), OPEN, R)
    i = np.arange(8)
    expected = np.mean(0.5 * (1 - np.cos(np.maximum(0.1 * i - DZ, 0.0))))
    assert nav.terms["yaw_path"][0] == pytest.approx(expected)
    assert nav.terms["yaw_rate"][0] == 0.0  # 0.1 rad per step is inside the 15-degree dead zone
    assert nav.terms["yaw_gross"][0] == 0.0
    theta = 0.1 * np.arange(16, 24)  # chunk 3: the yaw has drifted 1.6 .. 2.3 rad off the route
    assert nav.terms["yaw_gross"][2] == pytest.approx(np.clip(-np.cos(theta), 0, 1).mean())


def test_stop_chunk_truncates_navigation_credit():
    acts = FORWARD.copy()
    acts[8:16] = 0.0  # chunk 2 is a short-chunk STOP: nothing of it is navigation-scored
    nav = navigation_reward(acts, record(), OPEN, R)
    assert nav.scored[1].tolist() == [8, 8] and nav.valid[1]
    for k in ("progress", "goal", "route", "backward", "yaw_path"):
        assert nav.terms[k][1] == 0.0
    s_len = math.exp(-((2.0 / (0.5 * 2.0 + 0.1)) ** 2))
    assert nav.reward[1] == pytest.approx(0.15 * s_len)
    # a zero action mid-chunk ends the scored portion just before it
    acts = FORWARD.copy()
    acts[5] = 0.0
    nav = navigation_reward(acts, record(), OPEN, R)
    assert nav.scored[0].tolist() == [0, 5]
    assert nav.terms["progress"][0] == pytest.approx(1.0)  # 1.25 m gained over the 1.25 m of expert path


def test_goal_entry_masks_later_chunks_and_a_start_inside_masks_all():
    nav = navigation_reward(FORWARD, record(goal=(9.5, 4.0)), OPEN, R)
    # d = 3.5, so position 8 (x = 8) is the first inside: entry in chunk 1, the rest belongs to stopping
    assert nav.terms["entry"].tolist() == [1, 0, 0, 0] and nav.valid.tolist() == [True, False, False, False]
    assert nav.scored[0].tolist() == [0, 8]
    nav = navigation_reward(FORWARD, record(goal=(7.0, 4.0)), OPEN, R)
    assert not nav.valid.any() and not nav.terms["entry"].any() and not nav.reward.any()


def test_helpers():
    assert step_headings([[0, 0], [0, 0.25], [0, 0], [0.25, 0]]) == pytest.approx([0, math.pi / 2, math.pi / 2, 0])
    assert step_headings([[0, 0.25], [0.25, 0], [0, 0]]) == pytest.approx([0, -math.pi / 2, -math.pi / 2])
    assert deadzone([0.1, -0.5, 0.3], 0.2) == pytest.approx([0, -0.3, 0.1])
    assert polyline_distance([[1, 1], [3, 0], [-1, 0]], [[0, 0], [2, 0]]) == pytest.approx([1, 1, 1])
    assert polyline_distance([[3, 4]], [[0, 0]]) == pytest.approx([5])
    tang = nearest_tangents([[1, 0.1], [2.1, 1]], [[0, 0], [2, 0], [2, 0], [2, 2]])
    assert np.allclose(tang, [[1, 0], [0, 1]])
    assert nearest_tangents([[0, 0]], [[1, 1], [1, 1]]) is None


def test_bad_inputs():
    with pytest.raises(UserError, match="record lacks field"):
        RewardRecord.from_mapping({"pose": [0, 0, 0], "goal": [1, 1]})
    with pytest.raises(UserError, match="'expert_actions' must have shape 32x3"):
        RewardRecord(pose=np.zeros(3), goal=np.zeros(2), expert_actions=np.zeros((8, 3)),
                     expert_positions=np.zeros((33, 2)), route=np.zeros((2, 2)))
    other = room(rows=100, cols=100, name="other")
    with pytest.raises(UserError, match="belongs to scene"):
        navigation_reward(FORWARD, record(), other, R)
    rec = RewardRecord(**{**record().__dict__, "goal_radius": 3.0})
    with pytest.raises(UserError, match="goal radius"):
        navigation_reward(FORWARD, rec, OPEN, R)
    with pytest.raises(UserError, match="non-finite"):
        navigation_reward(np.full((32, 3), np.nan), record(), OPEN, R)


def test_record_from_a_dagger_chunk_row():
    from wnm3d_cli.data.images import encode_rgb
    from wnm3d_cli.sim.geometry import integrate_actions

    poses = integrate_actions((6.0, 4.0, 0.0), FORWARD)
    frame = np.zeros((8, 16, 3), np.uint8)
    row = {"pose": [6.0, 4.0, 0.0], "goal": [14.0, 4.0], "expert_actions": FORWARD.tolist(),
           "expert_poses": poses.tolist(), "expert_route": [[6.0, 4.0], [14.0, 4.0]], "scene_id": "open",
           "map_hash": OPEN.map_hash, "goal_radius_m": 1.5, "success_distance_m": 3.0, "episode_id": "e", "replan": 2,
           "future_images": [encode_rgb(frame, "png")] * 32}
    rec = RewardRecord.from_chunk_row(row, current_frame=frame)
    assert rec.future_frames.shape == (32, 8, 16, 3) and rec.expert_positions.shape == (33, 2)
    assert rec.label == "e#2" and rec.goal_radius == 1.5
    assert navigation_reward(FORWARD, rec, OPEN, R).reward[0] == pytest.approx(
        navigation_reward(FORWARD, record(), OPEN, R).reward[0])
    del row["expert_route"]
    with pytest.raises(UserError, match="expert_route"):
        RewardRecord.from_chunk_row(row)
