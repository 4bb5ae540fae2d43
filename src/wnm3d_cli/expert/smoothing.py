"""From an A* cell path to an executable, evenly spaced trajectory.

Three steps, each keeping every segment collision-free on the map it is given:

1. `shortcut`: greedy string pulling -- from each kept vertex jump to the farthest later vertex
   in line of sight. This removes the 8-connected zig-zag and leaves an any-angle polyline whose
   corners touch the planning margin (the route handed to instruction generation).
2. `smooth`: moving-average passes over a densified copy, endpoints fixed. Each vertex moves only
   if both of its segments stay free (else half, then a quarter of the move), so corners round off
   into the planning margin but never into the execution map.
3. `resample_chords`: samples at exactly `spacing` metres straight-line distance apart along the
   polyline (the last step takes the remainder), so every expert action translates by the recipe's
   metres per action. Chords cut curves slightly; where one would clip the map, that one step
   follows the polyline to its next vertex instead (shorter than `spacing`).

All coordinates here are pixel units (x / res, y / res) so the grid kernels need no scaling.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from ..sim.motion import segment_hit


@njit(cache=True)
def _free(grid, a, b):
    return segment_hit(grid, a[0], a[1], b[0], b[1]) > 1.0


@njit(cache=True, nogil=True)
def shortcut(grid, pts):
    """Greedy line-of-sight pruning of a (N, 2) polyline; the result keeps both endpoints."""
    n = pts.shape[0]
    if n <= 2:
        return pts.copy()
    keep = np.empty(n, dtype=np.int64)
    count = 0
    i = 0
    keep[count] = 0
    count += 1
    while i < n - 1:
        j = n - 1
        while j > i + 1 and not _free(grid, pts[i], pts[j]):
            j -= 1
        keep[count] = j
        count += 1
        i = j
    out = np.empty((count, 2))
    for k in range(count):
        out[k] = pts[keep[k]]
    return out


@njit(cache=True, nogil=True)
def densify(pts, step):
    """Insert evenly spaced points so no segment is longer than `step`; original vertices stay."""
    n = pts.shape[0]
    counts = np.empty(n - 1, dtype=np.int64) if n > 1 else np.empty(0, dtype=np.int64)
    total = 1
    for i in range(n - 1):
        d = np.hypot(pts[i + 1, 0] - pts[i, 0], pts[i + 1, 1] - pts[i, 1])
        counts[i] = max(1, int(np.ceil(d / step - 1e-9)))
        total += counts[i]
    out = np.empty((total, 2))
    out[0] = pts[0]
    k = 1
    for i in range(n - 1):
        m = counts[i]
        for j in range(1, m + 1):
            t = j / m
            out[k, 0] = pts[i, 0] + t * (pts[i + 1, 0] - pts[i, 0])
            out[k, 1] = pts[i, 1] + t * (pts[i + 1, 1] - pts[i, 1])
            k += 1
    return out


@njit(cache=True, nogil=True)
def smooth(grid, pts, window, passes):
    """Collision-checked moving-average smoothing; endpoints fixed, windows shrink near the ends."""
    out = pts.copy()
    n = out.shape[0]
    half = window // 2
    if n <= 2 or half <= 0:
        return out
    prev = out.copy()
    prop = np.empty(2)
    for _ in range(passes):
        prev[:] = out
        for i in range(1, n - 1):
            h = min(half, i, n - 1 - i)
            sx = 0.0
            sy = 0.0
            for j in range(i - h, i + h + 1):
                sx += prev[j, 0]
                sy += prev[j, 1]
            tx = sx / (2 * h + 1)
            ty = sy / (2 * h + 1)
            frac = 1.0
            for _try in range(3):
                prop[0] = prev[i, 0] + frac * (tx - prev[i, 0])
                prop[1] = prev[i, 1] + frac * (ty - prev[i, 1])
                if _free(grid, out[i - 1], prop) and _free(grid, prop, out[i + 1]):
                    out[i, 0] = prop[0]
                    out[i, 1] = prop[1]
                    break
                frac *= 0.5
    return out


@njit(cache=True, nogil=True)
def resample_chords(pts, spacing, grid, check):
    """Points along the polyline at straight-line distance `spacing` from one another.

    Starts at pts[0]; each next sample is where the polyline first leaves the circle of radius
    `spacing` around the current one; the goal pts[-1] closes the list with the remainder step.
    With `check`, a chord that would cut a corner into `grid` is replaced by the step to the next
    polyline vertex (shorter, but on the collision-free polyline itself).
    """
    n = pts.shape[0]
    cap = 8
    out = np.empty((cap, 2))
    out[0] = pts[0]
    count = 1
    qx, qy = pts[0, 0], pts[0, 1]
    seg = 0
    ax, ay = pts[0, 0], pts[0, 1]
    s2 = spacing * spacing
    while True:
        found = False
        seg0 = seg
        while seg < n - 1:
            bx, by = pts[seg + 1, 0], pts[seg + 1, 1]
            if (bx - qx) ** 2 + (by - qy) ** 2 >= s2:
                # exit point of segment a->b from the circle around q (a is inside)
                dx, dy = bx - ax, by - ay
                fx, fy = ax - qx, ay - qy
                a2 = dx * dx + dy * dy
                b1 = fx * dx + fy * dy
                c0 = fx * fx + fy * fy - s2
                disc = max(b1 * b1 - a2 * c0, 0.0)
                t = (-b1 + np.sqrt(disc)) / a2
                t = min(max(t, 0.0), 1.0)
                nx, ny = ax + t * dx, ay + t * dy
                if check and seg > seg0 and segment_hit(grid, qx, qy, nx, ny) <= 1.0:
                    seg = seg0 + 1
                    nx, ny = pts[seg, 0], pts[seg, 1]
                qx, qy = nx, ny
                ax, ay = qx, qy
                found = True
                break
            seg += 1
            ax, ay = bx, by
        if count == cap:
            grown = np.empty((2 * cap, 2))
            grown[:cap] = out
            out = grown
            cap *= 2
        last_x, last_y = out[count - 1, 0], out[count - 1, 1]
        if not found:
            gx, gy = pts[n - 1, 0], pts[n - 1, 1]
            if check and seg0 < n - 2 and segment_hit(grid, last_x, last_y, gx, gy) <= 1.0:
                # the closing chord too may only follow the polyline
                seg = seg0 + 1
                qx, qy = pts[seg, 0], pts[seg, 1]
                ax, ay = qx, qy
                out[count, 0] = qx
                out[count, 1] = qy
                count += 1
                continue
            if np.hypot(gx - last_x, gy - last_y) > 1e-9:
                out[count, 0] = gx
                out[count, 1] = gy
                count += 1
            else:
                out[count - 1, 0] = gx
                out[count - 1, 1] = gy
            break
        out[count, 0] = qx
        out[count, 1] = qy
        count += 1
    return out[:count].copy()


def tangent_headings(points: np.ndarray) -> np.ndarray:
    """Tangent yaw at each sample: central differences inside, one-sided at the two ends."""
    n = len(points)
    if n < 2:
        return np.zeros(n)
    diff = np.empty_like(points)
    diff[1:-1] = points[2:] - points[:-2]
    diff[0] = points[1] - points[0]
    diff[-1] = points[-1] - points[-2]
    return np.arctan2(diff[:, 1], diff[:, 0])
