import heapq
import math
import pickle

import numpy as np
import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.expert import ExpertPlan, Unreachable, expert_actions, expert_actions_from, geodesic_field, plan_expert
from wnm3d_cli.expert.astar import astar
from wnm3d_cli.expert.smoothing import resample_chords, shortcut, smooth, tangent_headings
from wnm3d_cli.recipe import ExpertConfig
from wnm3d_cli.sim.geometry import integrate_actions, wrap_angle
from wnm3d_cli.sim.motion import segments_free
from wnm3d_cli.sim.scene import AGENT_DILATION_PX, Scene, load_scene

RES = 0.05
CFG = ExpertConfig()


def make_scene(occupancy, name="hand") -> Scene:
    return Scene.from_occupancy(occupancy, name, RES)


def room(rows, cols):
    occ = np.zeros((rows, cols), dtype=bool)
    occ[0, :] = occ[-1, :] = occ[:, 0] = occ[:, -1] = True
    return occ


def cell_xy(r, c):
    return np.array([(c + 0.5) * RES, (r + 0.5) * RES])


# ---------------------------------------------------------------- A*


def brute_dijkstra(grid, start, goal):
    rows, cols = grid.shape
    dist = {start: 0.0}
    heap = [(0.0, start)]
    done = set()
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if (r, c) in done:
            continue
        done.add((r, c))
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == dc == 0:
                    continue
                nr, nc = r + dr, c + dc
                if not (0 <= nr < rows and 0 <= nc < cols) or grid[nr, nc]:
                    continue
                if dr and dc and (grid[r + dr, c] or grid[r, c + dc]):
                    continue
                nd = d + (math.sqrt(2) if dr and dc else 1.0)
                if nd < dist.get((nr, nc), math.inf) - 1e-12:
                    dist[(nr, nc)] = nd
                    heapq.heappush(heap, (nd, (nr, nc)))
    return dist.get(goal, math.inf)


def test_astar_matches_brute_force_dijkstra():
    rng = np.random.default_rng(3)
    checked = 0
    for _ in range(60):
        grid = rng.random((14, 17)) < 0.3
        free = np.argwhere(~grid)
        s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
        path, cost = astar(grid, s[0], s[1], g[0], g[1])
        expected = brute_dijkstra(grid, s, g)
        if math.isinf(expected):
            assert len(path) == 0 and math.isinf(cost)
            continue
        checked += 1
        assert cost == pytest.approx(expected, abs=1e-9)
        assert tuple(path[0]) == s and tuple(path[-1]) == g
        steps = np.diff(path, axis=0)
        assert np.all(np.abs(steps).max(axis=1) == 1)
        assert not grid[path[:, 0], path[:, 1]].any()
        length = np.where(np.abs(steps).sum(axis=1) == 2, math.sqrt(2), 1.0).sum()
        assert length == pytest.approx(cost)
        for (r, c), (dr, dc) in zip(path[:-1], steps):
            if dr and dc:  # never cuts a blocked corner
                assert not grid[r + dr, c] and not grid[r, c + dc]
    assert checked > 30


def test_astar_leaves_its_scratch_reset_between_maps_of_any_size():
    from concurrent.futures import ThreadPoolExecutor

    from wnm3d_cli.expert.astar import _SCRATCH

    rng = np.random.default_rng(11)
    cases = []
    for shape in [(40, 60), (9, 7), (40, 60), (30, 90), (9, 7)]:  # shrink, grow past the largest, repeat
        grid = rng.random(shape) < 0.25
        free = np.argwhere(~grid)
        s, g = (tuple(int(v) for v in free[i]) for i in rng.choice(len(free), 2, replace=False))
        cases.append((grid, s, g))

    def searches():  # in a fresh thread: the scratch is per thread and starts empty there
        first = [astar(grid, *s, *g) for grid, s, g in cases]
        for _ in range(2):  # again, in another order: each answer is what a fresh search gives
            for (grid, s, g), (path, cost) in reversed(list(zip(cases, first))):
                again, again_cost = astar(grid, *s, *g)
                assert np.array_equal(again, path) and (again_cost == cost or math.isinf(cost))
                assert cost == pytest.approx(brute_dijkstra(grid, s, g), abs=1e-9) or math.isinf(cost)
                assert np.isinf(_SCRATCH.g).all() and (_SCRATCH.parent == -1).all() and not _SCRATCH.closed.any()
        walled = np.zeros((6, 6), dtype=bool)
        walled[:, 3] = True  # an unreachable goal still resets what the search touched
        path, cost = astar(walled, 0, 0, 0, 5)
        assert len(path) == 0 and math.isinf(cost)
        assert np.isinf(_SCRATCH.g).all() and not _SCRATCH.closed.any()
        return _SCRATCH.size

    with ThreadPoolExecutor(max_workers=1) as pool:
        assert pool.submit(searches).result() == 30 * 90  # grown once to the largest map


def test_unreachable_tasks_name_their_reason():
    occ = room(40, 60)
    occ[:, 30] = True  # a full wall: two sealed rooms
    occ[10:14, 10:14] = True
    scene = make_scene(occ, "sealed")
    with pytest.raises(Unreachable) as err:
        plan_expert(scene, cell_xy(12, 12), cell_xy(20, 45), CFG)
    assert err.value.reason == "start blocked" and isinstance(err.value, UserError)
    with pytest.raises(Unreachable) as err:
        plan_expert(scene, cell_xy(20, 20), cell_xy(20, 31), CFG)  # next to the wall: inside its dilation
    assert err.value.reason == "goal blocked"
    with pytest.raises(Unreachable) as err:
        plan_expert(scene, cell_xy(20, 20), cell_xy(20, 45), CFG)
    assert err.value.reason == "no path"
    copy = pickle.loads(pickle.dumps(err.value))
    assert copy.reason == "no path" and str(copy) == str(err.value)
    with pytest.raises(Unreachable) as err:
        plan_expert(scene, (-1.0, 0.5), cell_xy(20, 45), CFG)
    assert err.value.reason == "start blocked"


# ---------------------------------------------------------------- geodesic field


def test_geodesic_straight_corridor_is_euclidean():
    occ = np.ones((30, 120), dtype=bool)
    occ[10:20, 2:118] = False
    scene = make_scene(occ, "corridor")
    goal = np.array([0.4, 0.75])
    field = geodesic_field(scene, goal, dilation_px=0)
    assert field.distance(goal) == 0.0
    xs = np.linspace(0.2, 5.8, 23)
    pts = np.column_stack([xs, np.full_like(xs, 0.75)])
    assert np.allclose(field.distance(pts), np.abs(xs - 0.4), atol=1e-9)
    off_axis = np.array([5.0, 0.9])
    assert field.distance(off_axis) == pytest.approx(np.hypot(4.6, 0.15), abs=1e-9)  # not octile
    assert field.distance(np.array([3.0, 0.1])) == math.inf  # 8 px inside the wall: too deep to snap
    assert field.distance(np.array([3.0, 0.48])) == pytest.approx(np.hypot(2.6, 0.27), abs=0.03)  # snaps


def test_geodesic_around_a_wall():
    occ = np.zeros((40, 41), dtype=bool)
    occ[:30, 20] = True  # wall from the bottom, gap above row 30
    scene = make_scene(occ, "wall")
    start, goal = cell_xy(5, 5), cell_xy(5, 35)
    field = geodesic_field(scene, goal, dilation_px=0)
    # continuous shortest path bends at the wall end's two corners (20, 30) and (21, 30) in pixels;
    # chains through cell centres bend at the free cells beside them, (19.5, 30.5) and (21.5, 30.5)
    s_px, g_px = start / RES, goal / RES
    exact = (np.hypot(*(s_px - [20, 30])) + 1.0 + np.hypot(*(g_px - [21, 30]))) * RES
    centres = (np.hypot(*(s_px - [19.5, 30.5])) + 2.0 + np.hypot(*(g_px - [21.5, 30.5]))) * RES
    octile = (30 * math.sqrt(2) + 20) * RES  # what a plain 8-connected Dijkstra gives
    d = field.distance(start)
    assert exact - 1e-9 <= d <= centres + 0.5 * RES
    assert d < octile - 0.1
    # on the same side in plain sight it is a straight line
    assert field.distance(cell_xy(20, 35)) == pytest.approx(15 * RES, abs=1e-9)


def test_geodesic_unreachable_is_inf_and_fields_are_cached():
    occ = room(40, 60)
    occ[:, 30] = True
    scene = make_scene(occ, "sealed2")
    field = geodesic_field(scene, cell_xy(20, 45), dilation_px=AGENT_DILATION_PX)
    assert field is geodesic_field(scene, cell_xy(20, 45), dilation_px=AGENT_DILATION_PX)
    d = field.distance(np.array([cell_xy(20, 15), cell_xy(20, 45), cell_xy(20, 40)]))
    assert d.shape == (3,) and d[0] == math.inf and d[1] == 0.0 and d[2] == pytest.approx(0.25)
    assert np.isinf(field.values[20, 15]) and field.values[20, 40] == pytest.approx(0.25)


def test_one_move_rule_for_astar_and_the_sweep():
    # moves() (the sweep's per-cell table) against the rule written out: inside, free, no corner cutting
    from wnm3d_cli.expert.astar import DC, DR, moves

    grid = np.random.default_rng(3).random((23, 31)) < 0.3
    table = moves(grid).reshape(grid.shape)
    for r in range(23):
        for c in range(31):
            want = 0
            for k in range(8):
                vr, vc = r + DR[k], c + DC[k]
                inside = 0 <= vr < 23 and 0 <= vc < 31
                if grid[r, c] or not inside or grid[vr, vc] or (k >= 4 and (grid[vr, c] or grid[r, vc])):
                    continue
                want |= 1 << k
            assert table[r, c] == want, (r, c)


def test_a_free_box_between_the_end_cells_means_a_clear_sight_line():
    # the sweep's shortcut: a segment whose end cells span a free box is clear without walking it,
    # for any segment -- lattice corners, axis-aligned and 45-degree ones, sub-cell start points
    from wnm3d_cli.expert.geodesic import _blocked_counts, _box_free
    from wnm3d_cli.sim.motion import segment_hit

    rng = np.random.default_rng(5)
    grid = rng.random((40, 50)) < 0.08
    table = _blocked_counts(grid)
    want = np.zeros((41, 51), dtype=np.int64)
    want[1:, 1:] = grid.astype(np.int64).cumsum(0).cumsum(1)
    np.testing.assert_array_equal(table, want)
    settled = 0
    for _ in range(20000):
        r0, c0, r1, c1 = rng.integers(0, 40), rng.integers(0, 50), rng.integers(0, 40), rng.integers(0, 50)
        kind = rng.integers(4)
        if kind == 1:
            r1 = r0 + (c1 - c0) if 0 <= r0 + (c1 - c0) < 40 else r0  # 45 degrees: through lattice corners
        start = (c0 + 0.5, r0 + 0.5) if kind < 3 else (c0 + rng.random(), r0 + rng.random())
        if grid[r0, c0] or grid[r1, c1]:
            continue
        if _box_free(table, r0, c0, r1, c1):
            settled += 1
            assert segment_hit(grid, start[0], start[1], c1 + 0.5, r1 + 0.5) > 1.0, (start, r1, c1)
    assert settled > 1000


def test_heap_pops_like_a_swapping_binary_heap_ties_included():
    # the hole-moving sifts must leave the layout (so the order of equal keys) of textbook swapping
    from wnm3d_cli.expert.astar import heap_pop, heap_push

    def push(h, key, val):
        h.append((key, val))
        i = len(h) - 1
        while i > 0 and not h[(i - 1) >> 1][0] <= h[i][0]:
            h[(i - 1) >> 1], h[i] = h[i], h[(i - 1) >> 1]
            i = (i - 1) >> 1

    def pop(h):
        top, last = h[0], h.pop()
        if h:
            h[0], i = last, 0
            while 2 * i + 1 < len(h):
                child = 2 * i + 1
                if child + 1 < len(h) and h[child + 1][0] < h[child][0]:
                    child += 1
                if h[i][0] <= h[child][0]:
                    break
                h[i], h[child] = h[child], h[i]
                i = child
        return top

    rng = np.random.default_rng(0)
    keys, vals = np.empty(512), np.empty(512, dtype=np.int64)
    ref, size, order = [], 0, 0
    for step in range(2000):
        if size and (size >= 500 or rng.random() < 0.45):
            key, val, size = heap_pop(keys, vals, size)
            assert (key, val) == pop(ref)
        else:
            key = float(rng.integers(0, 6))  # many ties
            size = heap_push(keys, vals, size, key, order)
            push(ref, key, order)
            order += 1
    assert size == len(ref)


# ---------------------------------------------------------------- smoothing, resampling, headings


def random_tasks(count, seed=0):
    rng = np.random.default_rng(seed)
    tasks = []
    for sid in ("seen-0000", "seen-0001", "seen-0002"):
        scene = load_scene(sid)
        free = np.argwhere(~scene.dilated_occupancy(AGENT_DILATION_PX))
        for _ in range(count):
            a, b = (free[rng.integers(len(free), size=2)][:, ::-1] + 0.5) * RES
            tasks.append((scene, a, b, float(rng.uniform(-math.pi, math.pi))))
    return tasks


def test_plans_on_real_scenes_are_collision_free_evenly_spaced_and_tangent():
    for scene, a, b, yaw in random_tasks(8):
        plan = plan_expert(scene, a, b, CFG)
        execution = scene.dilated_occupancy(AGENT_DILATION_PX)
        assert np.allclose(plan.points[0], a) and np.allclose(plan.points[-1], b)
        assert segments_free(execution, plan.points / RES)
        assert segments_free(execution, plan.smoothed / RES)
        assert segments_free(execution, plan.route / RES)
        steps = np.linalg.norm(np.diff(plan.points, axis=0), axis=1)
        assert np.allclose(steps[:-1], CFG.action_spacing_m, atol=1e-9)
        assert 0 < steps[-1] <= CFG.action_spacing_m + 1e-9
        assert plan.length_m == pytest.approx(steps.sum())
        assert plan.geodesic_m - 0.1 <= plan.length_m <= 1.25 * plan.geodesic_m + 0.3
        assert np.allclose(plan.headings, tangent_headings(plan.points))
        if len(plan.points) > 2:
            mid = plan.points[2:] - plan.points[:-2]
            assert np.allclose(plan.headings[1:-1], np.arctan2(mid[:, 1], mid[:, 0]))


def test_smoothing_never_enters_obstacles_and_keeps_endpoints():
    grid = np.zeros((30, 30), dtype=bool)
    grid[10:20, 10:20] = True
    pts = np.array([[5.5, 5.5], [5.5, 24.5], [24.5, 24.5]])  # an L hugging the block's corner
    dense = np.vstack([np.linspace(pts[0], pts[1], 40), np.linspace(pts[1], pts[2], 40)[1:]])
    grid_tight = grid.copy()
    grid_tight[:, :5] = True  # a wall just left of the route: smoothing may not bulge into it
    out = smooth(grid_tight, dense, 5, 3)
    assert np.array_equal(out[0], dense[0]) and np.array_equal(out[-1], dense[-1])
    assert segments_free(grid_tight, out)
    assert not np.allclose(out, dense)  # the corner was actually rounded


def test_shortcut_and_chord_resampling():
    grid = np.zeros((20, 20), dtype=bool)
    grid[5:15, 10] = True
    stair = np.array([[2.5, 10.5], [3.5, 11.5], [4.5, 12.5], [5.5, 13.5], [6.5, 14.5], [7.5, 15.5],
                      [8.5, 15.5], [9.5, 15.5], [10.5, 15.5], [11.5, 15.5], [15.5, 10.5]])
    route = shortcut(grid, stair)
    assert segments_free(grid, route) and len(route) < len(stair)
    assert np.array_equal(route[0], stair[0]) and np.array_equal(route[-1], stair[-1])
    line = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0]])
    samples = resample_chords(line, 1.0, np.zeros((1, 1), dtype=bool), False)
    gaps = np.linalg.norm(np.diff(samples, axis=0), axis=1)
    assert np.allclose(gaps[:-1], 1.0) and 0 < gaps[-1] <= 1.0
    assert np.allclose(samples[-1], [3.0, 4.0]) and np.allclose(samples[:4], [[0, 0], [1, 0], [2, 0], [3, 0]])


# ---------------------------------------------------------------- action targets


def hand_plan(points, headings):
    points = np.asarray(points, dtype=float)
    return ExpertPlan(
        scene_id="hand", start=points[0], goal=points[-1], points=points, headings=np.asarray(headings, float),
        route=points, smoothed=points, length_m=0.0, geodesic_m=0.0, spacing_m=1.0, dilation_px=6, turn_samples=0,
    )


def test_targets_follow_eq_physical_action_with_yaw_wrap():
    plan = hand_plan([[1, 1], [2, 1], [2, 2], [2, 3]], [3.0, -3.0, math.pi / 2, math.pi / 2])
    a = expert_actions(plan, 0, horizon=5)
    expected = np.array([
        [1.0, 0.0, wrap_angle(-6.0)],  # -3 - 3 = -6 rad wraps to 2 pi - 6 = +0.283
        [0.0, 1.0, wrap_angle(math.pi / 2 + 3.0)],
        [0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0],  # past the goal: zero motion
        [0.0, 0.0, 0.0],
    ])
    # anchored at yaw 3.0: world +x is local (cos 3, -sin 3), world +y is local (sin 3, cos 3)
    c, s = math.cos(3.0), math.sin(3.0)
    expected[0, :2] = [c, -s]
    expected[1, :2] = expected[2, :2] = [s, c]
    assert np.allclose(a, expected)
    assert a[0, 2] == pytest.approx(2 * math.pi - 6.0)
    # anchored at the corner (heading -3.0): the increments live in that one frame
    b = expert_actions(plan, 1, horizon=2)
    c, s = math.cos(-3.0), math.sin(-3.0)
    assert np.allclose(b[:, :2], [[s, c], [s, c]])


def test_targets_straight_route_and_initial_turn():
    scene = make_scene(room(40, 80), "open")
    start, goal = np.array([1.0, 1.0]), np.array([2.0, 1.0])
    plan = plan_expert(scene, start, goal, CFG, start_yaw=0.0)
    a = expert_actions(plan, 0, horizon=6)
    assert np.allclose(a[:4], [[0.25, 0, 0]] * 4, atol=1e-9) and np.allclose(a[4:], 0)
    # facing +y with the route along +x: one 45-degree in-place turn, then the rest while moving
    plan = plan_expert(scene, start, goal, CFG, start_yaw=math.pi / 2)
    a = expert_actions(plan, 0, horizon=7)
    q = -math.pi / 4
    assert plan.turn_samples == 1
    assert np.allclose(a, [[0, 0, q], [0, -0.25, q], [0, -0.25, 0], [0, -0.25, 0], [0, -0.25, 0], [0, 0, 0], [0, 0, 0]],
                       atol=1e-9)
    # an about-turn: three pure rotations of 45 degrees, yet the first 8-action block still moves
    plan = plan_expert(scene, start, np.array([3.0, 1.0]), CFG, start_yaw=math.pi)
    a = expert_actions(plan, 0, horizon=8)
    assert plan.turn_samples == 3
    assert np.allclose(np.abs(a[:4, 2]), math.pi / 4) and np.allclose(a[:3, :2], 0)
    assert np.linalg.norm(a[:, :2], axis=1).sum() > 0.15
    assert wrap_angle(math.pi + a[:, 2].sum()) == pytest.approx(0.0, abs=1e-9)


def test_targets_around_a_corner_integrate_back_to_the_plan():
    occ = np.ones((80, 80), dtype=bool)
    occ[5:25, 5:75] = False  # bottom corridor along x
    occ[5:75, 55:75] = False  # right corridor along y
    scene = make_scene(occ, "ell")
    plan = plan_expert(scene, cell_xy(15, 12), cell_xy(68, 65), CFG, start_yaw=0.0)
    for index in range(0, len(plan.points), 7):
        a = expert_actions(plan, index, horizon=32)
        k = min(32, len(plan.points) - 1 - index)
        poses = integrate_actions(plan.poses[index], a)
        assert np.allclose(poses[: k + 1, :2], plan.points[index : index + k + 1], atol=1e-9)
        assert np.allclose(wrap_angle(poses[: k + 1, 2] - plan.headings[index : index + k + 1]), 0, atol=1e-9)
        assert np.allclose(a[k:], 0)
    total_turn = wrap_angle(plan.headings[-1] - plan.headings[0])
    assert total_turn == pytest.approx(math.pi / 2, abs=0.05)
    a = expert_actions(plan, 0, horizon=len(plan.points) - 1)
    assert np.abs(a[:, 2]).max() < math.radians(46)  # the corner is spread over several actions
    assert np.allclose(expert_actions(plan, len(plan.points) - 1, 32), 0)


def test_expert_from_an_off_plan_pose_and_near_walls():
    tasks = random_tasks(3, seed=5)
    for scene, a, b, yaw in tasks:
        pose = np.array([a[0], a[1], yaw])
        acts = expert_actions_from(scene, pose, b, CFG, horizon=32)
        plan = plan_expert(scene, a, b, CFG, start_yaw=yaw)
        assert acts.shape == (32, 3)
        poses = integrate_actions(pose, acts)
        k = min(32, len(plan.points) - 1)
        assert np.allclose(poses[: k + 1, :2], plan.points[: k + 1])
    # a start inside the plan margin but free at the execution dilation still plans (endpoint opened up)
    occ = room(60, 100)
    scene = make_scene(occ, "margin")
    start = cell_xy(6, 50)  # 5 px from the wall row 0: blocked at 6 px, free at 4 px
    assert not scene.is_free(*start, 6) and scene.is_free(*start, 4)
    plan = plan_expert(scene, start, cell_xy(30, 50), CFG)
    assert plan.dilation_px == CFG.plan_dilation_px
    steps = np.linalg.norm(np.diff(plan.points, axis=0), axis=1)
    assert np.allclose(steps[1:-1], CFG.action_spacing_m) and 0 < steps[0] <= CFG.action_spacing_m + 1e-9
    assert segments_free(scene.dilated_occupancy(AGENT_DILATION_PX), plan.points / RES)
    # a gap that only the execution dilation leaves open: the whole plan falls back to it
    occ = room(60, 100)
    occ[:, 50] = True
    occ[26:36, 50] = False  # a 10-px gap: closed at 6 px, 2 px open at 4 px
    scene = make_scene(occ, "gap")
    plan = plan_expert(scene, cell_xy(30, 20), cell_xy(30, 80), CFG)
    assert plan.dilation_px == AGENT_DILATION_PX
    assert segments_free(scene.dilated_occupancy(AGENT_DILATION_PX), plan.points / RES)


def test_index_out_of_range_is_an_error():
    plan = hand_plan([[0, 0], [1, 0]], [0, 0])
    with pytest.raises(UserError):
        expert_actions(plan, 2)
