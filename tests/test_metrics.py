import math

import numpy as np
import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.expert import geodesic_field
from wnm3d_cli.metrics import aggregate, episode_metrics
from wnm3d_cli.sim.scene import Scene

RES = 0.05


def make_scene(occupancy, name="hand") -> Scene:
    return Scene.from_occupancy(occupancy, name, RES)


@pytest.fixture(scope="module")
def world():
    """A 10 m x 3 m hall (free y in [0.5, 2.5)) and a sealed closet at x > 10.5."""
    occ = np.ones((60, 240), dtype=bool)
    occ[10:50, 10:200] = False
    occ[10:50, 210:230] = False
    scene = make_scene(occ, "hall")
    goal = np.array([9.0, 1.5])
    return scene, goal, geodesic_field(scene, goal, dilation_px=0)


def line(x0, x1, n=11, y=1.5):
    return np.column_stack([np.linspace(x0, x1, n), np.full(n, y)])


def test_stop_inside_the_radius_succeeds(world):
    _, goal, field = world
    m = episode_metrics(line(1.0, 7.0), stopped=True, field=field)
    assert m["NE"] == pytest.approx(2.0)
    assert m["SR"] == 1.0 and m["OS"] == 1.0 and m["reachable"]
    assert m["TL"] == pytest.approx(6.0)
    assert m["SPL"] == 1.0  # l = 8 m, p = 6 m: l / max(l, p)
    assert m["geodesic_start"] == pytest.approx(8.0)


def test_stop_outside_the_radius_and_oracle_only(world):
    _, _, field = world
    m = episode_metrics(line(1.0, 5.0), stopped=True, field=field)  # stops 4 m away
    assert m["SR"] == 0.0 and m["OS"] == 0.0 and m["SPL"] == 0.0 and m["NE"] == pytest.approx(4.0)
    # passes within 1 m of the goal, comes back and stops 4 m away: oracle success only
    path = np.vstack([line(1.0, 8.0, 15), line(8.0, 5.0, 7)[1:]])
    m = episode_metrics(path, stopped=True, field=field)
    assert m["OS"] == 1.0 and m["SR"] == 0.0 and m["oracle_distance"] == pytest.approx(1.0)
    assert m["TL"] == pytest.approx(10.0)
    # inside the radius but no STOP (ran out of steps): no success
    m = episode_metrics(line(1.0, 8.5), stopped=False, field=field)
    assert m["SR"] == 0.0 and m["OS"] == 1.0 and m["SPL"] == 0.0


class TableField:
    """A stand-in field answering exact distances from a table keyed by x."""

    def __init__(self, table):
        self.table = table

    def distance(self, xy):
        return np.array([self.table[float(x)] for x in np.asarray(xy)[:, 0]])


def test_thresholds_are_strict_and_zero_distance_counts(world):
    _, goal, field = world
    exact = TableField({0.0: 5.0, 1.0: 3.0})
    m = episode_metrics(np.array([[0.0, 0.0], [1.0, 0.0]]), stopped=True, field=exact)
    assert m["NE"] == 3.0 and m["SR"] == 0.0 and m["OS"] == 0.0  # exactly r is not inside
    zero = TableField({0.0: 5.0, 1.0: 0.0})
    m = episode_metrics(np.array([[0.0, 0.0], [1.0, 0.0]]), stopped=True, field=zero)
    assert m["NE"] == 0.0 and m["OS"] == 1.0 and m["SR"] == 1.0  # exactly 0 is a success (GN-Bench bug)
    assert m["SPL"] == 1.0
    m = episode_metrics(line(1.0, 9.0, 17), stopped=True, field=field)  # ends on the goal itself
    assert m["NE"] == 0.0 and m["OS"] == 1.0 and m["SR"] == 1.0
    # starting on the goal and stopping at once: l = p = 0 -> SPL 1, not NaN
    m = episode_metrics(np.array([goal]), stopped=True, field=field)
    assert m["SPL"] == 1.0 and m["TL"] == 0.0 and m["OS"] == 1.0


def test_spl_with_a_detour(world):
    _, _, field = world
    # l = 8 m; the agent goes out 1 m sideways and back (2 m extra) and stops 1 m short
    path = np.array([[1.0, 1.5], [4.0, 1.5], [4.0, 2.0], [4.0, 1.0], [4.0, 1.5], [8.0, 1.5]])
    m = episode_metrics(path, stopped=True, field=field)
    assert m["TL"] == pytest.approx(3.0 + 0.5 + 1.0 + 0.5 + 4.0)
    assert m["SR"] == 1.0
    assert m["SPL"] == pytest.approx(8.0 / 9.0)
    # an explicit geodesic start distance is used as given
    m = episode_metrics(path, stopped=True, field=field, geodesic_start=10.0)
    assert m["SPL"] == pytest.approx(1.0)


def test_unreachable_goal_is_reported_not_zeroed(world):
    _, _, field = world
    closet = np.array([[11.0, 1.5], [11.2, 1.5]])
    bad = episode_metrics(closet, stopped=True, field=field)
    assert not bad["reachable"] and math.isinf(bad["NE"]) and bad["SR"] == 0.0
    good = episode_metrics(line(1.0, 7.0), stopped=True, field=field)
    miss = episode_metrics(line(1.0, 3.0), stopped=True, field=field)
    agg = aggregate([good, bad, miss])
    assert agg["episodes"] == 3 and agg["unreachable"] == 1 and agg["scored"] == 2
    assert agg["NE"] == pytest.approx((2.0 + 6.0) / 2)  # the infinite one is not averaged in (nor as 0)
    assert agg["SR"] == pytest.approx(0.5) and agg["OS"] == pytest.approx(0.5)
    assert agg["SPL"] == pytest.approx(0.5) and agg["TL"] == pytest.approx((6.0 + 2.0) / 2)
    assert "unreachable" in agg["note"]
    for key in ("SR", "OS", "SPL"):
        assert 0.0 <= agg[key] <= 1.0


def test_aggregate_edge_cases(world):
    _, _, field = world
    empty = aggregate([])
    assert empty["episodes"] == 0 and empty["SR"] is None and empty["NE"] is None
    only_bad = aggregate([episode_metrics(np.array([[11.0, 1.5]]), True, field)])
    assert only_bad["unreachable"] == 1 and only_bad["SR"] is None
    # reachable start, but an end position the field cannot reach: scored, left out of NE only
    ends_lost = episode_metrics(np.array([[1.0, 1.5], [11.0, 1.5]]), True, field)
    agg = aggregate([ends_lost, episode_metrics(line(1.0, 7.0), True, field)])
    assert agg["infinite_ne"] == 1 and agg["NE"] == pytest.approx(2.0) and agg["SR"] == pytest.approx(0.5)
    with pytest.raises(UserError):
        episode_metrics(np.zeros((0, 2)), True, field)


def test_wilson_interval_by_hand():
    from wnm3d_cli.metrics import wilson_interval

    # 3 of 4, z = 1.96: centre (0.75 + 3.8416/8) / (1 + 3.8416/4) = 1.2302 / 1.9604,
    # half 1.96 * sqrt(0.75 * 0.25 / 4 + 3.8416 / 64) / 1.9604
    lo, hi = wilson_interval(3, 4, z=1.96)
    centre, half = 1.2302 / 1.9604, 1.96 * math.sqrt(0.046875 + 0.060025) / 1.9604
    assert lo == pytest.approx(centre - half, abs=1e-12) and hi == pytest.approx(centre + half, abs=1e-12)
    assert (round(lo, 4), round(hi, 4)) == (0.3006, 0.9544)
    # 0 of 30 (the cpu recipe's old per-split count): [0, z^2 / (n + z^2)], not a zero-width interval
    lo, hi = wilson_interval(0, 30)
    assert lo == 0.0 and hi == pytest.approx(1.959963984540054 ** 2 / (30 + 1.959963984540054 ** 2))
    assert wilson_interval(30, 30)[1] == 1.0 and wilson_interval(30, 30)[0] == pytest.approx(1 - hi)
    assert wilson_interval(0, 3) == (0.0, pytest.approx(0.5614970317550454))  # smoke: 3 episodes a split
    # 30 of 100: 0.2189 .. 0.3958 (the "about 8 points" of standard error near 30 %)
    assert tuple(round(v, 4) for v in wilson_interval(30, 100)) == (0.2189, 0.3958)
    assert wilson_interval(0, 0) is None
    with pytest.raises(UserError):
        wilson_interval(5, 4)
