"""Grid search kernels: a binary heap and 8-connected A* on a blocked-cell raster.

Moves cost 1 (orthogonal) and sqrt(2) (diagonal); a diagonal move needs both cells sharing the
corner to be free, the same rule the motion sweep applies, so every A* step is executable. The
octile heuristic is exact on an empty grid, hence admissible and consistent: the returned path
is a shortest 8-connected path. Ties in f prefer the larger g (deeper nodes), which expands far
fewer cells on open floors without changing optimality.
"""

from __future__ import annotations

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


@njit(cache=True, nogil=True)
def astar(grid, sr, sc, gr, gc):
    """Shortest 8-connected path of cells from (sr, sc) to (gr, gc) as (K, 2) rows/cols.

    Returns (path, cost); an empty path and cost inf when the goal cannot be reached. Both end
    cells must be free (the caller checks and names which one is blocked).
    """
    rows, cols = grid.shape
    n = rows * cols
    g = np.full(n, np.inf)
    parent = np.full(n, -1, dtype=np.int64)
    closed = np.zeros(n, dtype=np.bool_)
    cap = 8 * n + 8
    keys = np.empty(cap)
    vals = np.empty(cap, dtype=np.int64)
    start = sr * cols + sc
    goal = gr * cols + gc
    g[start] = 0.0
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
                g[v] = cand
                parent[v] = u
                size = heap_push(keys, vals, size, cand + _octile(ur + DR[k], uc + DC[k], gr, gc) - tie * cand, v)
    if not closed[goal]:
        return np.empty((0, 2), dtype=np.int64), np.inf
    count = 1
    v = goal
    while v != start:
        v = parent[v]
        count += 1
    path = np.empty((count, 2), dtype=np.int64)
    v = goal
    for i in range(count - 1, -1, -1):
        path[i, 0] = v // cols
        path[i, 1] = v - (v // cols) * cols
        v = parent[v]
    return path, g[goal]
