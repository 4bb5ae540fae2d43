"""Small line and bar charts drawn with Pillow, for reports that must come out byte-identical.

matplotlib is not a dependency of the package; Pillow is, and its drawing is a pure function of
the calls made, so a figure depends only on its data. Figures are drawn at twice their size and
downsampled, which smooths lines and text without any antialiasing support in ImageDraw.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Sequence

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from ..io import atomic_path

SUPERSAMPLE = 2
INK = (40, 40, 40)
GRID = (225, 225, 225)
MUTED = (150, 150, 150)
# colour-blind-safe pairs (Okabe-Ito): dark for the main series, light for its companion
BLUE, LIGHT_BLUE = (0, 114, 178), (86, 180, 233)
ORANGE, LIGHT_ORANGE = (213, 94, 0), (230, 159, 0)
GREEN, PURPLE, GREY = (0, 158, 115), (204, 121, 167), (110, 110, 110)
SERIES = (BLUE, ORANGE, GREEN, PURPLE, LIGHT_BLUE, LIGHT_ORANGE, GREY)


def font(size: int) -> ImageFont.ImageFont:
    try:
        return ImageFont.load_default(size=size * SUPERSAMPLE)
    except TypeError:  # Pillow < 10.1 has only the fixed bitmap font
        return ImageFont.load_default()


def nice_ticks(lo: float, hi: float, count: int = 5, integer: bool = False) -> list[float]:
    """Round tick values (1, 2, 2.5 or 5 times a power of ten) covering [lo, hi]; with ``integer``
    whole numbers only (steps and updates)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi <= lo:
        hi = lo + (abs(lo) or 1.0)
    raw = (hi - lo) / max(1, count)
    if integer:
        raw = max(raw, 1.0)
    power = 10.0 ** math.floor(math.log10(raw))
    factors = (1, 2, 5, 10) if integer else (1, 2, 2.5, 5, 10)
    step = next(m * power for m in factors if m * power >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks, k = [], 0
    while first + k * step <= hi + 1e-9 * step:
        ticks.append(round(first + k * step, 12))
        k += 1
    return ticks


def tick_label(value: float, ticks: Sequence[float]) -> str:
    """A tick value with as many decimals as its spacing needs (and no '-0'); scientific notation
    only for very large or very small magnitudes."""
    biggest = max((abs(t) for t in ticks), default=abs(value))
    if value == 0:
        return "0"
    if biggest >= 1e5 or 0 < biggest < 1e-3:
        return f"{value:.1e}"
    decimals = 2
    if len(ticks) > 1:
        step = abs(ticks[1] - ticks[0])
        power = math.floor(math.log10(step) + 1e-9)
        decimals = min(8, max(0, -power + (1 if round(step / 10.0 ** power, 6) == 2.5 else 0)))
    text = f"{value:.{decimals}f}"
    return "0" if float(text) == 0 else text


def padded_range(values: Sequence[float | None], include_zero: bool = False) -> tuple[float, float]:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    if include_zero:
        finite.append(0.0)
    if not finite:
        return 0.0, 1.0
    lo, hi = min(finite), max(finite)
    if hi == lo:
        pad = abs(hi) * 0.1 or 1.0
        return lo - pad, hi + pad
    pad = 0.05 * (hi - lo)
    return (lo if include_zero and lo == 0 else lo - pad), hi + pad


class Figure:
    """A white canvas with a title; panels are placed on it in figure pixels."""

    def __init__(self, width: int, height: int, title: str | None = None):
        self.width, self.height = width, height
        self.image = Image.new("RGB", (width * SUPERSAMPLE, height * SUPERSAMPLE), (255, 255, 255))
        self.draw = ImageDraw.Draw(self.image)
        if title:
            self.text((width / 2, 6), title, size=16, anchor="ma")

    def text(self, xy: tuple[float, float], text: str, size: int = 11, fill=INK, anchor: str = "la") -> None:
        s = SUPERSAMPLE
        self.draw.text((xy[0] * s, xy[1] * s), text, fill=fill, font=font(size), anchor=anchor)

    def text_width(self, text: str, size: int = 11) -> float:
        return self.draw.textlength(text, font=font(size)) / SUPERSAMPLE

    def line(self, points: Sequence[tuple[float, float]], fill, width: float = 1.0) -> None:
        s = SUPERSAMPLE
        if len(points) >= 2:
            self.draw.line([(x * s, y * s) for x, y in points], fill=fill, width=max(1, round(width * s)),
                           joint="curve")

    def rect(self, box: tuple[float, float, float, float], fill=None, outline=None, width: float = 1.0) -> None:
        s = SUPERSAMPLE
        x0, y0, x1, y1 = box
        self.draw.rectangle((min(x0, x1) * s, min(y0, y1) * s, max(x0, x1) * s, max(y0, y1) * s), fill=fill,
                            outline=outline, width=max(1, round(width * s)))

    def legend(self, xy: tuple[float, float], items: Sequence[tuple[str, tuple[int, int, int]]], size: int = 11,
               swatch: str = "line") -> None:
        """A horizontal legend starting at ``xy`` (figure pixels)."""
        x, y = xy
        for label, colour in items:
            if swatch == "box":
                self.rect((x, y - 5, x + 12, y + 5), fill=colour)
            else:
                self.line([(x, y), (x + 16, y)], colour, 2.5)
            self.text((x + 20, y), label, size=size, anchor="lm")
            x += 28 + self.text_width(label, size)

    def to_array(self) -> np.ndarray:
        im = self.image.resize((self.width, self.height), Image.LANCZOS)
        return np.asarray(im, dtype=np.uint8).copy()

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            Image.fromarray(self.to_array()).save(tmp, format="PNG")
        return path


class Panel:
    """Data axes in a figure box: ``box`` = (left, top, right, bottom) of the plotting area."""

    def __init__(self, fig: Figure, box: tuple[float, float, float, float], xlim: tuple[float, float],
                 ylim: tuple[float, float], title: str | None = None, xlabel: str | None = None,
                 ylabel: str | None = None, xticks: Sequence[float] | None = None,
                 yticks: Sequence[float] | None = None, xtick_labels: Sequence[str] | None = None,
                 integer_x: bool = False):
        self.fig, self.box = fig, box
        self.xlim = xlim if xlim[1] > xlim[0] else (xlim[0] - 0.5, xlim[0] + 0.5)
        self.ylim = ylim if ylim[1] > ylim[0] else (ylim[0] - 0.5, ylim[0] + 0.5)
        left, top, right, bottom = box
        yt = list(yticks) if yticks is not None else nice_ticks(*self.ylim, count=4)
        yt = [t for t in yt if self.ylim[0] - 1e-12 <= t <= self.ylim[1] + 1e-12]
        for t in yt:
            _, py = self.px(self.xlim[0], t)
            fig.line([(left, py), (right, py)], GRID, 1)
            fig.text((left - 4, py), tick_label(t, yt), size=9, anchor="rm")
        if xtick_labels is not None and xticks is not None:
            for t, label in zip(xticks, xtick_labels):
                fig.text((self.px(t, 0)[0], bottom + 4), label, size=9, anchor="ma")
        else:
            xt = (list(xticks) if xticks is not None
                  else nice_ticks(*self.xlim, count=5 if integer_x else 4, integer=integer_x))
            xt = [t for t in xt if self.xlim[0] - 1e-12 <= t <= self.xlim[1] + 1e-12]
            for t in xt:
                px, _ = self.px(t, self.ylim[0])
                fig.line([(px, bottom), (px, bottom + 3)], INK, 1)
                fig.text((px, bottom + 5), tick_label(t, xt), size=9, anchor="ma")
        fig.rect(box, outline=MUTED, width=1)
        if title:
            fig.text(((left + right) / 2, top - 4), title, size=11, anchor="md")
        if xlabel:
            fig.text(((left + right) / 2, bottom + 18), xlabel, size=9, fill=GREY, anchor="ma")
        if ylabel:
            fig.text((left, top - 16), ylabel, size=9, fill=GREY, anchor="ld")

    def px(self, x: float, y: float) -> tuple[float, float]:
        left, top, right, bottom = self.box
        fx = (x - self.xlim[0]) / (self.xlim[1] - self.xlim[0])
        fy = (y - self.ylim[0]) / (self.ylim[1] - self.ylim[0])
        return left + fx * (right - left), bottom - fy * (bottom - top)

    def _clip_y(self, y: float) -> float:
        return min(max(y, self.ylim[0]), self.ylim[1])

    def line(self, xs: Sequence[float], ys: Sequence[float | None], colour, width: float = 1.5) -> None:
        """A polyline; gaps (None) split it, values outside the y range are clamped to the frame."""
        run: list[tuple[float, float]] = []
        for x, y in zip(xs, ys):
            if y is None or not math.isfinite(y):
                self.fig.line(run, colour, width)
                run = []
                continue
            run.append(self.px(x, self._clip_y(y)))
        if len(run) == 1:
            px, py = run[0]
            self.fig.rect((px - 1.5, py - 1.5, px + 1.5, py + 1.5), fill=colour)
        self.fig.line(run, colour, width)

    def bar(self, x: float, width: float, y: float, colour, label: str | None = None) -> None:
        x0, y0 = self.px(x - width / 2, max(self.ylim[0], 0.0))
        x1, y1 = self.px(x + width / 2, self._clip_y(y))
        self.fig.rect((x0, y0, x1, y1), fill=colour)
        if label is not None:
            self.fig.text(((x0 + x1) / 2, y1 - 2), label, size=8, anchor="md")

    def mark(self, x: float, width: float, y: float, colour=INK) -> None:
        """A short horizontal tick at ``y`` across a bar's width (a reference value)."""
        x0, py = self.px(x - width / 2, self._clip_y(y))
        x1, _ = self.px(x + width / 2, y)
        self.fig.line([(x0, py), (x1, py)], colour, 2)

    def note(self, text: str, size: int = 11) -> None:
        left, top, right, bottom = self.box
        self.fig.text(((left + right) / 2, (top + bottom) / 2), text, size=size, fill=MUTED, anchor="mm")


def smooth(values: Sequence[float | None], window: int) -> list[float | None]:
    """Trailing moving average over the last ``window`` finite values (gaps stay gaps)."""
    out: list[float | None] = []
    recent: list[float] = []
    for v in values:
        if v is None:
            out.append(None)
            continue
        recent.append(v)
        if len(recent) > window:
            recent.pop(0)
        out.append(sum(recent) / len(recent))
    return out


def grid_boxes(rows: int, cols: int, width: int, height: int, top: int = 40, left: int = 60, right: int = 28,
               bottom: int = 40, hgap: int = 60, vgap: int = 64) -> list[list[tuple[float, float, float, float]]]:
    """Plotting-area boxes of a rows x cols grid of panels filling the figure."""
    pw = (width - left - right - (cols - 1) * hgap) / cols
    ph = (height - top - bottom - (rows - 1) * vgap) / rows
    return [[(left + c * (pw + hgap), top + r * (ph + vgap), left + c * (pw + hgap) + pw, top + r * (ph + vgap) + ph)
             for c in range(cols)] for r in range(rows)]
