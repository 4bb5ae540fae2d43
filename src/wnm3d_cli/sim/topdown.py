"""Top-down maps of a scene with routes, trajectories and agents drawn on top.

Used to look at a scene (`wnm3d render --map`) and, later, to plot evaluation episodes, so the
drawing takes plain arrays (world metres) and returns an image rather than writing files. The
image is north-up: world +y points up (the raster's row 0 is at the bottom).
"""

from __future__ import annotations

import functools
import math

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..errors import UserError
from .scene import COLOURS, Scene

KIND_TINTS = {
    "bedroom": (214, 200, 236),
    "kitchen": (250, 226, 180),
    "living room": (204, 230, 200),
    "bathroom": (190, 224, 240),
    "hallway": (226, 222, 214),
    "office": (240, 210, 200),
    "dining room": (236, 236, 190),
}
_WALL = (58, 58, 64)
_DOOR = (176, 112, 52)
_ROUTE = (40, 90, 220)
_TRAJECTORY = (230, 80, 30)
_START = (30, 160, 70)
_GOAL = (210, 30, 50)
_AGENT = (20, 20, 20)


@functools.lru_cache(maxsize=8)
def _font(size: int):
    try:
        return ImageFont.load_default(size=size)
    except TypeError:  # Pillow < 10.1 has only the bitmap font
        return ImageFont.load_default()


class _Canvas:
    """World metres -> image pixels for one scene at a given scale (pixels per raster cell)."""

    def __init__(self, scene: Scene, scale: int):
        self.res = scene.resolution
        self.rows = scene.shape[0]
        self.scale = scale

    def xy(self, x: float, y: float) -> tuple[float, float]:
        return (x / self.res * self.scale, (self.rows - y / self.res) * self.scale)

    def length(self, metres: float) -> float:
        return metres / self.res * self.scale


def _points(value, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] < 2:
        raise UserError(f"{name} must be an (N, 2) or (N, 3) array of world points, got shape {arr.shape}")
    return arr


def _arrow(draw: ImageDraw.ImageDraw, canvas: _Canvas, x: float, y: float, yaw: float, colour, size_m: float) -> None:
    """A filled triangle pointing along yaw (counter-clockwise from +x)."""
    tip = (x + size_m * math.cos(yaw), y + size_m * math.sin(yaw))
    back = 0.6 * size_m
    left = (x - back * math.cos(yaw - 0.6), y - back * math.sin(yaw - 0.6))
    right = (x - back * math.cos(yaw + 0.6), y - back * math.sin(yaw + 0.6))
    draw.polygon([canvas.xy(*tip), canvas.xy(*left), canvas.xy(*right)], fill=colour, outline=(255, 255, 255))


def _fov(draw: ImageDraw.ImageDraw, canvas: _Canvas, x: float, y: float, yaw: float, hfov_deg: float, colour) -> None:
    reach = 1.2
    half = math.radians(hfov_deg) / 2.0
    arc = [(x + reach * math.cos(yaw + a), y + reach * math.sin(yaw + a)) for a in np.linspace(-half, half, 9)]
    draw.line([canvas.xy(x, y)] + [canvas.xy(*p) for p in arc] + [canvas.xy(x, y)], fill=colour, width=1)


def draw_map(
    scene: Scene,
    route=None,
    trajectory=None,
    start=None,
    goal=None,
    goal_radius: float | None = None,
    scale: int = 3,
    agent=None,
    hfov_deg: float | None = None,
    labels: bool = True,
    title: str | None = None,
) -> np.ndarray:
    """The scene seen from above as a uint8 (H, W, 3) image.

    route, trajectory: (N, 2) or (N, 3) world points (trajectory headings, when given, are drawn
    as ticks); start, agent: (x, y) or (x, y, yaw); goal: (x, y); goal_radius: metres (e.g. the
    success distance); scale: image pixels per 0.05 m raster cell.
    """
    scale = max(1, int(scale))
    canvas = _Canvas(scene, scale)
    rows, cols = scene.shape
    base = np.empty((rows, cols, 3), dtype=np.uint8)
    base[:] = _WALL
    for room in scene.rooms:
        base[scene.room_map == room.index] = KIND_TINTS.get(room.kind, (220, 220, 220))
    base[(scene.room_map < 0) & ~scene.occupancy] = (235, 235, 235)
    for lm in scene.landmarks:
        mask = scene.landmark_map == lm.index
        base[mask] = COLOURS.get(lm.colour, (128, 128, 128))
    image = Image.fromarray(base[::-1]).resize((cols * scale, rows * scale), Image.NEAREST)
    draw = ImageDraw.Draw(image)

    for lm in scene.landmarks:
        x0, y0, x1, y1 = lm.bounds
        (a, b), (c, d) = canvas.xy(x0, y1), canvas.xy(x1, y0)
        draw.rectangle([a, b, c - 1, d - 1], outline=(20, 20, 20), width=1)
    for door in scene.doors:
        cx, cy = door.centre
        half = door.width / 2.0
        ends = [(cx - half, cy), (cx + half, cy)] if door.axis == "x" else [(cx, cy - half), (cx, cy + half)]
        draw.line([canvas.xy(*ends[0]), canvas.xy(*ends[1])], fill=_DOOR, width=max(2, scale))

    if labels:
        font = _font(max(10, 4 * scale))
        small = _font(max(8, 3 * scale))
        for room in scene.rooms:
            draw.text(canvas.xy(*room.centre), room.kind, fill=(40, 40, 40), font=font, anchor="mm")
        for lm in scene.landmarks:
            x, y = lm.centre
            draw.text(canvas.xy(x, y), lm.category, fill=(10, 10, 10), font=small, anchor="mm",
                      stroke_width=1, stroke_fill=(255, 255, 255))

    if goal is not None and goal_radius is not None and goal_radius > 0:
        gx, gy = float(goal[0]), float(goal[1])
        r = canvas.length(goal_radius)
        px, py = canvas.xy(gx, gy)
        draw.ellipse([px - r, py - r, px + r, py + r], outline=_GOAL, width=max(1, scale // 2))
    if route is not None:
        pts = _points(route, "route")
        if len(pts) > 1:
            draw.line([canvas.xy(x, y) for x, y in pts[:, :2]], fill=_ROUTE, width=max(2, scale), joint="curve")
    if trajectory is not None:
        pts = _points(trajectory, "trajectory")
        if len(pts) > 1:
            draw.line([canvas.xy(x, y) for x, y in pts[:, :2]], fill=_TRAJECTORY, width=max(2, scale), joint="curve")
        if pts.shape[1] >= 3:
            step = max(1, len(pts) // 24)
            for x, y, yaw in pts[::step, :3]:
                tip = (x + 0.25 * math.cos(yaw), y + 0.25 * math.sin(yaw))
                draw.line([canvas.xy(x, y), canvas.xy(*tip)], fill=_TRAJECTORY, width=max(1, scale // 2))
    if start is not None:
        sx, sy = float(start[0]), float(start[1])
        r = max(3.0, canvas.length(0.15))
        px, py = canvas.xy(sx, sy)
        draw.ellipse([px - r, py - r, px + r, py + r], fill=_START, outline=(255, 255, 255))
        if len(start) >= 3:
            _arrow(draw, canvas, sx, sy, float(start[2]), _START, 0.35)
    if goal is not None:
        gx, gy = float(goal[0]), float(goal[1])
        px, py = canvas.xy(gx, gy)
        r = max(4.0, canvas.length(0.2))
        star = []
        for k in range(10):
            a = math.pi / 2 + k * math.pi / 5
            rr = r if k % 2 == 0 else 0.45 * r
            star.append((px + rr * math.cos(a), py - rr * math.sin(a)))
        draw.polygon(star, fill=_GOAL, outline=(255, 255, 255))
    if agent is not None:
        ax, ay = float(agent[0]), float(agent[1])
        yaw = float(agent[2]) if len(agent) >= 3 else 0.0
        if hfov_deg is not None and len(agent) >= 3:
            _fov(draw, canvas, ax, ay, yaw, hfov_deg, _AGENT)
        _arrow(draw, canvas, ax, ay, yaw, _AGENT, 0.4)
    if title:
        draw.text((4, 4), title, fill=(255, 255, 255), font=_font(max(10, 4 * scale)))
    return np.asarray(image, dtype=np.uint8).copy()
