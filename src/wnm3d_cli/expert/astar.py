"""Grid search kernels: a binary heap and 8-connected A* on a blocked-cell raster.

Moves cost 1 (orthogonal) and sqrt(2) (diagonal); a diagonal move needs both cells sharing the
corner to be free, the same rule the motion sweep applies, so every A* step is executable. The
octile heuristic is exact on an empty grid, hence admissible and consistent: the returned path
is a shortest 8-connected path. Ties in f prefer the larger g (deeper nodes), which expands far
fewer cells on open floors without changing optimality.
"""

from __future__ import annotations

import threading

import numpy as np
from numba import njit

SQRT2 = np.sqrt(2.0)
# neighbour offsets (dr, dc): four orthogonal then four diagonal
DR = np.array([-1, 1, 0, 0, -1, -1, 1, 1], dtype=np.int64)
DC = np.array([0, 0, -1, 1, -1, 1, -1, 1], dtype=np.int64)


# A binary min-heap of (key, value) in two arrays. The sifts move a hole instead of swapping: the
# same comparisons and the same final layout as swapping, so the same pop order on ties (what keeps
# plans and fields bit-identical), with half the memory traffic.


@njit(cache=True)
def heap_push(keys, vals, size, key, val):
    i = size
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        vals[i] = vals[parent]
        i = parent
    keys[i] = key
    vals[i] = val
    return size + 1


@njit(cache=True)
def heap_pop(keys, vals, size):
    key = keys[0]
    val = vals[0]
    size -= 1
    last_key = keys[size]
    last_val = vals[size]
    i = 0
    while True:
        left = 2 * i + 1
        if left >= size:
            break
        right = left + 1
        child = right if right < size and keys[right] < keys[left] else left
        if last_key <= keys[child]:
            break
        keys[i] = keys[child]
        vals[i] = vals[child]
        i = child
    keys[i] = last_key
    vals[i] = last_val
    return key, val, size


@njit(cache=True, inline="always")
def allowed_moves(grid, r, c):
    """Bit k set when the move from free cell (r, c) to its neighbour k is allowed.

    Allowed: inside the map, onto a free cell, and for a diagonal, both cells sharing the corner
    free (no corner cutting). The one move rule of A* and of the geodesic sweep.
    """
    rows, cols = grid.shape
    mask = 0
    for k in range(8):
        vr = r + DR[k]
        vc = c + DC[k]
        if vr < 0 or vc < 0 or vr >= rows or vc >= cols or grid[vr, vc]:
            continue
        if k >= 4 and (grid[vr, c] or grid[r, vc]):
            continue
        mask |= 1 << k
    return mask


@njit(cache=True, nogil=True)
def moves(grid):
    """`allowed_moves` of every free cell (flat; 0 on blocked cells), for whole-map sweeps."""
    rows, cols = grid.shape
    out = np.zeros(rows * cols, dtype=np.uint8)
    for r in range(rows):
        for c in range(cols):
            if not grid[r, c]:
                out[r * cols + c] = allowed_moves(grid, r, c)
    return out


@njit(cache=True)
def _octile(r, c, gr, gc):
    dr = abs(r - gr)
    dc = abs(c - gc)
    return (SQRT2 - 1.0) * min(dr, dc) + max(dr, dc)


class _Scratch(threading.local):
    """Per-thread search arrays, kept between calls at the size of the largest map seen.

    A search touches a few thousand of a map's ~50 k cells; fresh full-size arrays cost their
    fill and page faults on every call (a large share of an A* call in a collection worker), so
    the kernel resets just the cells it touched before it returns."""

    def __init__(self) -> None:  # runs once in every thread that touches the scratch
        self._allocate(0)

    @property
    def size(self) -> int:
        return len(self.g)

    def _allocate(self, n: int) -> None:
        self.g = np.full(n, np.inf)
        self.parent = np.full(n, -1, dtype=np.int64)
        self.closed = np.zeros(n, dtype=np.bool_)
        self.touched = np.empty(n, dtype=np.int64)
        self.keys = np.empty(8 * n + 8)
        self.vals = np.empty(8 * n + 8, dtype=np.int64)

    def take(self, n: int):
        if self.size < n:
            self._allocate(n)
        return self.g, self.parent, self.closed, self.touched, self.keys, self.vals


_SCRATCH = _Scratch()


def astar(grid, sr, sc, gr, gc):
    """Shortest 8-connected path of cells from (sr, sc) to (gr, gc) as (K, 2) rows/cols.

    Returns (path, cost); an empty path and cost inf when the goal cannot be reached. Both end
    cells must be free (the caller checks and names which one is blocked).
    """
    return _astar(grid, int(sr), int(sc), int(gr), int(gc), *_SCRATCH.take(grid.size))


@njit(cache=True, nogil=True)
def _astar(grid, sr, sc, gr, gc, g, parent, closed, touched, keys, vals):
    """`astar` on scratch arrays that arrive reset (g inf, parent -1, closed False) and leave reset."""
    rows, cols = grid.shape
    start = sr * cols + sc
    goal = gr * cols + gc
    g[start] = 0.0
    touched[0] = start
    count = 1
    tie = 1e-9
    size = heap_push(keys, vals, 0, _octile(sr, sc, gr, gc), start)
    while size > 0:
        _, u, size = heap_pop(keys, vals, size)
        if closed[u]:
            continue
        closed[u] = True
        if u == goal:
            break
        ur = u // cols
        uc = u - ur * cols
        mask = allowed_moves(grid, ur, uc)
        for k in range(8):
            if not (mask >> k) & 1:
                continue
            v = u + DR[k] * cols + DC[k]
            if closed[v]:
                continue
            cand = g[u] + (1.0 if k < 4 else SQRT2)
            if cand < g[v]:
                if g[v] == np.inf:
                    touched[count] = v
                    count += 1
                g[v] = cand
                parent[v] = u
                size = heap_push(keys, vals, size, cand + _octile(ur + DR[k], uc + DC[k], gr, gc) - tie * cand, v)
    cost = g[goal]
    if closed[goal]:
        steps = 1
        v = goal
        while v != start:
            v = parent[v]
            steps += 1
        path = np.empty((steps, 2), dtype=np.int64)
        v = goal
        for i in range(steps - 1, -1, -1):
            path[i, 0] = v // cols
            path[i, 1] = v - (v // cols) * cols
            v = parent[v]
    else:
        path = np.empty((0, 2), dtype=np.int64)
        cost = np.inf
    for i in range(count):
        v = touched[i]
        g[v] = np.inf
        parent[v] = -1
        closed[v] = False
    return path, cost
