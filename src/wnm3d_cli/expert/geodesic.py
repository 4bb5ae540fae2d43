"""Geodesic distance to a goal over the free space of a dilated occupancy map.

The field is one any-angle Dijkstra sweep from the goal (Lazy Theta* ordering): a cell's value is
the length of a chain of straight, collision-free segments back to the goal, so distances across
open floor are Euclidean rather than the up-to-8% longer octile distances of a plain 8-connected
search. This matters for the metrics: success is a 3 m threshold on this distance and SPL divides
by it. Values stay within about a pixel of the exact continuous shortest path (chains bend at
cell centres next to obstacle corners, not at the corners themselves).

A query at an arbitrary point relaxes once more from the 3x3 neighbourhood, so `distance(goal)`
is exactly 0 and points between cell centres are not rounded to them. Points inside the dilated
obstacle (or off the map) snap to the nearest connected free cell within `SNAP_RADIUS_PX`; farther
than that, or in a region with no route to the goal, the distance is `inf` -- never 0 or NaN.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
from numba import njit

from ..sim.motion import segment_hit
from ..sim.scene import AGENT_DILATION_PX, Scene
from .astar import DC, DR, SQRT2, heap_pop, heap_push, moves

SNAP_RADIUS_PX = 6  # how far a blocked query point may be pulled onto free floor
CACHE_SIZE = 64  # fields kept (about 0.7 MB each on a benchmark scene)
_NO_PARENT = -2
_SOURCE = -1


@njit(cache=True)
def _los(grid, u0, v0, u1, v1):
    return segment_hit(grid, u0, v0, u1, v1) > 1.0


@njit(cache=True)
def _nearest_free(grid, r0, c0, u, v, radius, g):
    """The free cell (with finite g when g is given) whose centre is closest to point (u, v), if within ~`radius`."""
    rows, cols = grid.shape
    best = -1
    best_d = np.inf
    for r in range(r0 - radius, r0 + radius + 1):
        if r < 0 or r >= rows:
            continue
        for c in range(c0 - radius, c0 + radius + 1):
            if c < 0 or c >= cols or grid[r, c]:
                continue
            if g.shape[0] > 0 and not np.isfinite(g[r * cols + c]):
                continue
            du = c + 0.5 - u
            dv = r + 0.5 - v
            d = du * du + dv * dv
            if d < best_d and d <= (radius + 0.5) * (radius + 0.5):
                best_d = d
                best = r * cols + c
    return best


@njit(cache=True, nogil=True)
def _blocked_counts(grid):
    """Summed-area table: [r, c] = blocked cells in rows < r and columns < c."""
    rows, cols = grid.shape
    table = np.zeros((rows + 1, cols + 1), dtype=np.int32)
    for r in range(rows):
        run = 0
        for c in range(cols):
            run += grid[r, c]
            table[r + 1, c + 1] = table[r, c + 1] + run
    return table


@njit(cache=True, inline="always")
def _box_free(table, r0, c0, r1, c1):
    """Whether the cells between (r0, c0) and (r1, c1), corners included, are all free."""
    if r0 > r1:
        r0, r1 = r1, r0
    if c0 > c1:
        c0, c1 = c1, c0
    return table[r1 + 1, c1 + 1] - table[r0, c1 + 1] - table[r1 + 1, c0] + table[r0, c0] == 0


@njit(cache=True, nogil=True)
def _sweep(grid, su, sv, g0, sr, sc):
    """Any-angle Dijkstra from the source point (su, sv) lying in free cell (sr, sc); pixel units.

    The traversal of a sight line only visits cells between its end cells (it is monotone; a
    corner crossing's two extra cells lie between them too), so when that box holds no blocked
    cell the line is clear without walking it. That settles about 40 % of the lines on the
    benchmark's maps, with the same answers, and the sweep takes 0.86 of the time."""
    rows, cols = grid.shape
    n = rows * cols
    allowed = moves(grid)
    blocked = _blocked_counts(grid)
    step = DR * cols + DC
    g = np.full(n, np.inf)
    parent = np.full(n, _NO_PARENT, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    cap = 8 * n + 8
    keys = np.empty(cap)
    vals = np.empty(cap, dtype=np.int64)
    s = sr * cols + sc
    g[s] = g0 + np.hypot(sc + 0.5 - su, sr + 0.5 - sv)
    parent[s] = _SOURCE
    size = heap_push(keys, vals, 0, g[s], s)
    while size > 0:
        key, u, size = heap_pop(keys, vals, size)
        if closed[u] or key > g[u]:
            continue
        ur = u // cols
        uc = u - ur * cols
        mask = allowed[u]
        p = parent[u]
        if p == _SOURCE:
            pu, pv = su, sv
        else:
            pr = p // cols
            pu, pv = p - pr * cols + 0.5, pr + 0.5
        clear = _box_free(blocked, int(np.floor(pv)), int(np.floor(pu)), ur, uc)
        if not (clear or segment_hit(grid, pu, pv, uc + 0.5, ur + 0.5) > 1.0):
            # the optimistic parent is not visible: take the best closed neighbour (Lazy Theta*)
            best = np.inf
            best_n = _NO_PARENT
            for k in range(8):
                if not (mask >> k) & 1:
                    continue
                w = u + step[k]
                if closed[w]:
                    cand = g[w] + (1.0 if k < 4 else SQRT2)
                    if cand < best:
                        best = cand
                        best_n = w
            g[u] = best
            parent[u] = best_n
            p = best_n
            pr = p // cols
            pu, pv = p - pr * cols + 0.5, pr + 0.5
        closed[u] = True
        gp = g0 if p == _SOURCE else g[p]
        for k in range(8):
            if not (mask >> k) & 1:
                continue
            v = u + step[k]
            if closed[v]:
                continue
            cand = gp + np.hypot(uc + DC[k] + 0.5 - pu, ur + DR[k] + 0.5 - pv)
            if cand < g[v]:
                g[v] = cand
                parent[v] = p
                size = heap_push(keys, vals, size, cand, v)
    return g, parent


@njit(cache=True, nogil=True)
def _query(grid, g, parent, su, sv, g0, pts, snap_radius):
    """Distances (pixel units) from each (u, v) point to the source; inf when unreachable."""
    rows, cols = grid.shape
    out = np.full(pts.shape[0], np.inf)
    for i in range(pts.shape[0]):
        u = pts[i, 0]
        v = pts[i, 1]
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        r0 = int(np.floor(v))
        c0 = int(np.floor(u))
        inside = 0 <= r0 < rows and 0 <= c0 < cols and not grid[r0, c0]
        if not inside:
            near = _nearest_free(grid, min(max(r0, 0), rows - 1), min(max(c0, 0), cols - 1), u, v, snap_radius, g)
            if near >= 0:
                nr = near // cols
                out[i] = g[near] + np.hypot(near - nr * cols + 0.5 - u, nr + 0.5 - v)
            continue
        best = np.inf
        for r in range(r0 - 1, r0 + 2):
            for c in range(c0 - 1, c0 + 2):
                if r < 0 or c < 0 or r >= rows or c >= cols or grid[r, c]:
                    continue
                w = r * cols + c
                if not np.isfinite(g[w]):
                    continue
                p = parent[w]
                if p == _SOURCE:
                    pu, pv, gp = su, sv, g0
                else:
                    pr = p // cols
                    pu, pv, gp = p - pr * cols + 0.5, pr + 0.5, g[p]
                cand = gp + np.hypot(u - pu, v - pv)
                if cand < best and _los(grid, pu, pv, u, v):
                    best = cand
                cand = g[w] + np.hypot(u - (c + 0.5), v - (r + 0.5))
                if cand < best and _los(grid, c + 0.5, r + 0.5, u, v):
                    best = cand
        out[i] = best
    return out


@dataclass(frozen=True, eq=False)
class GeodesicField:
    """Geodesic distances to one goal in one scene on the `dilation_px`-dilated occupancy."""

    scene_id: str
    goal_xy: tuple[float, float]
    dilation_px: int
    resolution: float
    grid: np.ndarray  # bool blocked raster the field was computed on
    values_px: np.ndarray  # (rows * cols,) cell-centre distances in pixels, inf unreachable
    parent: np.ndarray  # (rows * cols,) any-angle parent cell, -1 the source point
    source_px: tuple[float, float]  # the source point in pixel units (the goal, or its snap)
    source_offset_m: float  # goal -> source distance when the goal itself had to snap

    @property
    def goal_valid(self) -> bool:
        """Whether the goal (possibly snapped) lies on free floor."""
        return bool(np.isfinite(self.source_offset_m))

    @property
    def values(self) -> np.ndarray:
        """(rows, cols) distances in metres at cell centres; inf on blocked or unreachable cells."""
        return (self.values_px * self.resolution).reshape(self.grid.shape)

    def distance(self, xy):
        """Geodesic metres from `xy` ((2,) or (..., 2) world points) to the goal; inf when unreachable."""
        pts = np.asarray(xy, dtype=np.float64)
        if pts.shape[-1] != 2:
            raise ValueError(f"distance expects (..., 2) points, got shape {pts.shape}")
        flat = pts.reshape(-1, 2) / self.resolution
        if not self.goal_valid:
            d = np.full(flat.shape[0], np.inf)
        else:
            d = _query(
                self.grid, self.values_px, self.parent, self.source_px[0], self.source_px[1],
                self.source_offset_m / self.resolution, np.ascontiguousarray(flat), SNAP_RADIUS_PX,
            ) * self.resolution
        if pts.ndim == 1:
            return float(d[0])
        return d.reshape(pts.shape[:-1])


_CACHE: OrderedDict = OrderedDict()
_CACHE_LOCK = threading.Lock()  # a collection plans on a helper thread while another renders


def geodesic_field(scene: Scene, goal_xy, dilation_px: int = AGENT_DILATION_PX) -> GeodesicField:
    """The (cached) geodesic field to `goal_xy` in `scene`; a blocked goal snaps like a query point."""
    goal = np.asarray(goal_xy, dtype=np.float64).reshape(2)
    key = (scene.map_hash, scene.shape, scene.resolution, int(dilation_px), round(float(goal[0]), 6), round(float(goal[1]), 6))
    with _CACHE_LOCK:
        field = _CACHE.get(key)
        if field is not None:
            _CACHE.move_to_end(key)
            return field
    field = _compute(scene, goal, int(dilation_px))
    with _CACHE_LOCK:
        _CACHE[key] = field
        while len(_CACHE) > CACHE_SIZE:
            _CACHE.popitem(last=False)
    return field


def _compute(scene: Scene, goal: np.ndarray, dilation_px: int) -> GeodesicField:
    grid = scene.dilated_occupancy(dilation_px)
    res = float(scene.resolution)
    rows, cols = grid.shape
    gu, gv = goal[0] / res, goal[1] / res
    r, c = int(np.floor(gv)), int(np.floor(gu))
    su, sv, offset = gu, gv, 0.0
    if not (0 <= r < rows and 0 <= c < cols and not grid[r, c]):
        near = _nearest_free(
            grid, min(max(r, 0), rows - 1), min(max(c, 0), cols - 1), gu, gv, SNAP_RADIUS_PX, np.empty(0)
        )
        if near < 0:
            values = np.full(rows * cols, np.inf)
            parent = np.full(rows * cols, _NO_PARENT, dtype=np.int64)
            return GeodesicField(scene.scene_id, (float(goal[0]), float(goal[1])), dilation_px, res, grid,
                                 values, parent, (gu, gv), float("inf"))
        r, c = divmod(int(near), cols)
        su, sv = c + 0.5, r + 0.5
        offset = float(np.hypot(su - gu, sv - gv)) * res
    values, parent = _sweep(grid, su, sv, offset / res, r, c)
    values.setflags(write=False)
    parent.setflags(write=False)
    return GeodesicField(scene.scene_id, (float(goal[0]), float(goal[1])), dilation_px, res, grid,
                         values, parent, (float(su), float(sv)), offset)
