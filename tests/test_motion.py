import math

import numpy as np
import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.sim.geometry import integrate_actions
from wnm3d_cli.sim.motion import CONTACT_BACKOFF_M, execute, segment_hit
from wnm3d_cli.sim.scene import Scene, load_scene

RES = 0.05


def make_scene(occupancy, name="hand") -> Scene:
    return Scene.from_occupancy(occupancy, name, RES)


def walled_room():
    occ = np.zeros((60, 60), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    occ[:, 40] = True  # a wall at x in [2.0, 2.05)
    return make_scene(occ, "walled")


def test_free_motion_matches_the_ideal_integration():
    scene = walled_room()
    pose = np.array([0.5, 0.5, 0.3])
    actions = np.array([[0.25, 0.0, 0.1], [0.25, 0.1, -0.2], [0.0, 0.25, 0.5], [0.1, -0.05, 0.0]])
    out = execute(scene, pose, actions, dilation_px=0)
    assert np.allclose(out.poses, integrate_actions(pose, actions))
    assert np.allclose(out.ideal, out.poses)
    assert not out.collided.any() and out.collisions == 0
    assert np.allclose(out.translation, np.linalg.norm(actions[:, :2], axis=1))


def test_increments_live_in_the_anchor_frame_and_yaw_accumulates_separately():
    scene = walled_room()
    pose = np.array([1.0, 1.0, math.pi / 2])  # facing +y
    actions = np.array([[0.0, 0.0, math.pi / 2], [0.3, 0.0, 0.0], [0.0, 0.2, 0.0]])
    out = execute(scene, pose, actions, dilation_px=0)
    # the turn does not rotate later increments: forward stays world +y, left stays world -x
    assert np.allclose(out.poses[:, :2], [[1.0, 1.0], [1.0, 1.0], [1.0, 1.3], [0.8, 1.3]])
    assert out.poses[-1, 2] == pytest.approx(-math.pi)  # pi/2 + pi/2 wrapped to [-pi, pi)


def test_motion_clips_at_a_wall_and_recovers():
    scene = walled_room()
    pose = np.array([1.5, 1.0, 0.0])
    actions = np.array([[1.0, 0.0, 0.4], [0.0, 0.5, 0.0], [0.3, 0.0, 0.0], [-0.5, 0.0, 0.0]])
    out = execute(scene, pose, actions, dilation_px=0)
    wall_x = 40 * RES
    assert out.collided.tolist() == [True, False, True, False]
    assert out.poses[1, 0] == pytest.approx(wall_x - CONTACT_BACKOFF_M, abs=1e-9)  # stops at the last free point
    assert out.poses[1, 1] == pytest.approx(1.0)
    assert out.poses[1, 2] == pytest.approx(0.4)  # the yaw still turns
    assert np.allclose(out.poses[2, :2], [wall_x - CONTACT_BACKOFF_M, 1.5])  # continues from where it is
    assert out.poses[3, 0] == pytest.approx(out.poses[2, 0], abs=2e-4)  # pressing on: (almost) no progress
    assert np.allclose(out.poses[4, :2], out.poses[3, :2] + [-0.5, 0.0])
    assert out.translation[0] == pytest.approx(wall_x - CONTACT_BACKOFF_M - 1.5)
    assert out.ideal[1, 0] == pytest.approx(2.5)  # the ideal pose ignores the wall


def test_dilation_thickens_the_wall():
    scene = walled_room()
    out = execute(scene, np.array([1.5, 1.0, 0.0]), np.array([[1.0, 0.0, 0.0]]), dilation_px=4)
    assert out.poses[1, 0] == pytest.approx((40 - 4) * RES - CONTACT_BACKOFF_M, abs=1e-9)


def test_no_diagonal_squeeze_between_corner_touching_cells():
    occ = np.zeros((10, 10), dtype=bool)
    occ[4, 5] = occ[5, 4] = True  # two blocked cells meeting at the lattice corner (5, 5)
    scene = make_scene(occ, "squeeze")
    out = execute(scene, np.array([4.5 * RES, 4.5 * RES, 0.0]), np.array([[RES, RES, 0.0]]), dilation_px=0)
    assert out.collided[0] and np.hypot(*(out.poses[1, :2] - out.poses[0, :2])) < 0.5 * RES * math.sqrt(2) + 1e-9


def test_segment_hit_agrees_with_dense_sampling():
    rng = np.random.default_rng(0)
    grid = rng.random((40, 40)) < 0.08
    for _ in range(400):
        a, b = rng.uniform(0, 40, size=(2, 2))
        t = segment_hit(grid, a[0], a[1], b[0], b[1])
        ts = np.linspace(0.0, 1.0, 4001)
        pts = a + ts[:, None] * (b - a)
        cells = np.floor(pts).astype(int)
        hit = grid[cells[:, 1], cells[:, 0]]
        if hit.any():
            first = ts[np.argmax(hit)]
            assert t <= first + 1e-9  # never later than a sampled contact
            if t < first - 2.0 / 4000:  # earlier only when it grazes a blocked cell's corner
                p = a + t * (b - a)
                assert np.max(np.abs(p - np.round(p))) < 1e-6
        elif t <= 1.0:  # only corner touches can be hits the samples miss
            p = a + t * (b - a)
            assert np.max(np.abs(p - np.round(p))) < 1e-6


def test_blocked_start_and_bad_input_are_errors():
    scene = walled_room()
    with pytest.raises(UserError):
        execute(scene, np.array([2.01, 1.0, 0.0]), np.zeros((1, 3)), dilation_px=0)
    with pytest.raises(UserError):
        execute(scene, np.array([1.0, 1.0, 0.0]), np.array([[np.nan, 0, 0]]), dilation_px=0)


def test_execution_on_a_benchmark_scene_stays_on_free_floor():
    scene = load_scene("seen-0001")
    grid = scene.dilated_occupancy(4)
    free = np.argwhere(~grid)
    rng = np.random.default_rng(1)
    r, c = free[rng.integers(len(free))]
    pose = np.array([(c + 0.5) * RES, (r + 0.5) * RES, 0.0])
    actions = np.column_stack([rng.normal(0.3, 0.2, 64), rng.normal(0, 0.3, 64), rng.normal(0, 0.3, 64)])
    out = execute(scene, pose, actions)
    cells = np.floor(out.poses[:, :2] / RES).astype(int)
    assert not grid[cells[:, 1], cells[:, 0]].any()
    assert out.collisions > 0  # a 64-step random walk meets a wall in a flat of this size
