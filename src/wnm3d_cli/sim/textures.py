"""Procedural surface textures and per-scene materials for the raycaster.

Optical flow, SSIM and a learned video autoencoder only mean something on frames with real
mid/high-frequency structure, so every wall, floor and furniture surface carries a periodic
texture with 2-D detail from centimetres to decimetres (pure stripes would leave flow
ill-posed along them). Textures are grey-level patterns shared by every scene (a "catalogue"
of wallpapers, tilings and floorings); a scene picks a variant, a scale and an offset per room
from its seed and colours the pattern with the room's colours, so a scene's look is a pure
function of the scene. Landmark furniture uses low-contrast patterns so its named colour stays
recognisable. Each texture ships a box-filtered mip pyramid so distant or oblique surfaces are
sampled without aliasing (flicker would read as spurious motion).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from .scene import COLOURS, WALL_HEIGHT_M, Scene

TEXTURE_LOG2 = 8
TEXTURE_SIZE = 1 << TEXTURE_LOG2  # texels per tile side; tiles wrap
TEXELS_PER_M = 100.0  # nominal density (1 cm texels, 2.56 m tile); rooms vary it by +-20 %
LEVELS = TEXTURE_LOG2 + 1
VARIANTS = 3
WALL_FAMILIES = ("plaster", "wallpaper", "tiles", "damask")
FLOOR_FAMILIES = ("planks", "checker", "carpet", "mosaic")
FURNITURE_FAMILIES = ("wood", "fabric", "panel", "foliage")
FURNITURE_FAMILY = {
    "bed": "fabric", "sofa": "fabric", "armchair": "fabric",
    "wardrobe": "wood", "tv stand": "wood", "dining table": "wood", "desk": "wood",
    "bookshelf": "wood", "cabinet": "wood",
    "refrigerator": "panel", "stove": "panel", "counter": "panel", "bathtub": "panel",
    "toilet": "panel", "sink": "panel",
    "plant": "foliage",
}
KIND_WALL, KIND_FLOOR, KIND_FURNITURE, KIND_CEILING = 0, 1, 2, 3
SKIRTING_M = 0.08
_BANK_SEED = 20240611  # the catalogue is part of the benchmark version, not of a scene


@dataclass(frozen=True)
class TextureBank:
    """All textures with their mip pyramids, packed as rows of one flat uint8 array."""

    texels: np.ndarray  # (T, sum of level areas) uint8
    offsets: np.ndarray  # (LEVELS,) int64 start of each level inside a row
    names: tuple[str, ...]

    def index(self, name: str) -> int:
        return self.names.index(name)

    def level(self, texture: int, level: int) -> np.ndarray:
        size = TEXTURE_SIZE >> level
        start = int(self.offsets[level])
        return self.texels[texture, start : start + size * size].reshape(size, size)


@dataclass(frozen=True)
class Materials:
    """One scene's material table and per-cell material raster (local material ids).

    Layout of ids: walls of room r = r, floors of room r = R + r, default wall = 2R, default
    floor = 2R + 1, ceiling = 2R + 2, landmark i = 2R + 3 + i.
    """

    floats: np.ndarray  # (M, 9) float32: colour lo (3), colour hi (3), texels/m, u offset, v offset
    ints: np.ndarray  # (M, 3) int32: texture, kind, wall material of the owning room (-1 none)
    cell: np.ndarray  # (rows, cols) int32 material of each cell's column; -1 for walls / outside
    ao: np.ndarray  # (rows, cols) float32 ambient occlusion of floor/ceiling near obstacles
    default_wall: int
    default_floor: int
    ceiling: int


# ----------------------------------------------------------------------------- pattern helpers

def _grid() -> tuple[np.ndarray, np.ndarray]:
    v, u = np.mgrid[0:TEXTURE_SIZE, 0:TEXTURE_SIZE].astype(np.float64)
    return u, v


def _noise(rng: np.random.Generator, lo: float, hi: float, slope: float = 1.0, aniso=(1.0, 1.0)) -> np.ndarray:
    """Periodic band-limited noise (cycles per tile in [lo, hi], power-law slope), zero mean, unit std."""
    n = TEXTURE_SIZE
    f = np.fft.fftfreq(n) * n
    fu = f[None, :] * aniso[0]
    fv = f[:, None] * aniso[1]
    r = np.hypot(fu, fv)
    r[0, 0] = 1.0
    filt = r ** (-slope) * np.exp(-((r / hi) ** 2)) * (1.0 - np.exp(-((r / lo) ** 2)))
    filt[0, 0] = 0.0
    out = np.real(np.fft.ifft2(np.fft.fft2(rng.standard_normal((n, n))) * filt))
    return (out - out.mean()) / (out.std() + 1e-12)


def _unit(x: np.ndarray) -> np.ndarray:
    lo, hi = np.percentile(x, [1.0, 99.0])
    return np.clip((x - lo) / max(hi - lo, 1e-9), 0.0, 1.0)


def _smooth_step(x: np.ndarray, width: float) -> np.ndarray:
    return np.clip(0.5 + x / max(width, 1e-9), 0.0, 1.0)


def _grout(coord: np.ndarray, period: float, width: float) -> np.ndarray:
    """1 on a grout line of the given width every `period` texels, softly 0 elsewhere."""
    d = np.abs(((coord + 0.5 * period) % period) - 0.5 * period)
    return np.clip(1.0 - (d - 0.5 * width), 0.0, 1.0)


def _cells(rng: np.random.Generator, u: np.ndarray, v: np.ndarray, pu: int, pv: int, lo: float, hi: float) -> np.ndarray:
    """A random tone per (pu x pv)-texel cell of a periodic lattice."""
    tones = rng.uniform(lo, hi, size=(TEXTURE_SIZE // pv, TEXTURE_SIZE // pu))
    return tones[(v // pv).astype(int) % tones.shape[0], (u // pu).astype(int) % tones.shape[1]]


# ----------------------------------------------------------------------------- families

def _wall(family: str, rng: np.random.Generator) -> np.ndarray:
    u, v = _grid()
    tau = 2 * np.pi / TEXTURE_SIZE
    if family == "plaster":
        base = 0.55 * _noise(rng, 3, 40, 1.0) + 0.45 * _noise(rng, 40, 140, 0.0)
        trowel = _noise(rng, 2, 12, 1.5, aniso=(1.0, 2.5))
        return _unit(base + 0.6 * trowel)
    if family == "wallpaper":
        k = int(rng.choice([8, 12, 16]))  # stripe pairs per tile -> 32, 21, 16 cm
        mu = TEXTURE_SIZE / k
        stripes = _smooth_step(np.cos(tau * k * u) - 0.1, 0.3)
        pin = _grout(u + mu / 2, mu, 1.5)
        du = np.abs((u % mu) - mu / 2) / mu
        dv = np.abs(((v + mu / 2 * ((u // mu) % 2)) % mu) - mu / 2) / mu
        diamonds = _smooth_step(0.22 - (du + dv), 0.04)
        pattern = 0.35 * stripes + 0.6 * diamonds - 0.4 * pin
        return _unit(pattern + 0.12 * _noise(rng, 30, 140, 0.3) + 0.1 * _noise(rng, 3, 20, 1.0))
    if family == "tiles":
        size = int(rng.choice([16, 32]))
        stagger = bool(rng.integers(2))
        uu = u + (size / 2) * ((v // size) % 2) if stagger else u
        tone = _cells(rng, uu, v, size, size, 0.55, 0.95)
        grout = np.maximum(_grout(uu, size, 1.6), _grout(v, size, 1.6))
        glaze = 0.06 * _noise(rng, 20, 120, 0.5)
        return _unit(tone * (1 - 0.75 * grout) + glaze)
    if family == "damask":
        k = int(rng.choice([8, 12]))
        a, b = tau * k * (u + v) / 2, tau * k * (u - v) / 2
        motif = np.cos(a) * np.cos(b) + 0.5 * np.cos(2 * a) * np.cos(2 * b) + 0.25 * np.cos(tau * 4 * k * u)
        return _unit(motif + 0.35 * _noise(rng, 25, 120, 0.5))
    raise ValueError(family)


def _floor(family: str, rng: np.random.Generator) -> np.ndarray:
    u, v = _grid()
    if family == "planks":
        width = int(rng.choice([12, 16]))  # plank width (texels), planks run along u
        length = 128
        row = (v // width).astype(int)
        shift = rng.integers(0, length // 8, size=TEXTURE_SIZE // width + 1)[row % (TEXTURE_SIZE // width)] * 8
        uu = u + shift
        tone = _cells(rng, uu, v, length, width, 0.5, 0.95)
        grain = _noise(rng, 6, 160, 0.6, aniso=(8.0, 1.0))
        knots = _noise(rng, 4, 30, 1.0)
        seams = np.maximum(_grout(v, width, 1.0), _grout(uu, length, 1.0))
        return _unit(tone + 0.12 * grain + 0.05 * knots - 0.5 * seams)
    if family == "checker":
        size = int(rng.choice([32, 64]))
        check = (((u // size) + (v // size)) % 2) * 0.55 + 0.25
        veins = np.abs(_noise(rng, 3, 60, 1.0))
        grout = np.maximum(_grout(u, size, 1.5), _grout(v, size, 1.5))
        return _unit(check - 0.12 * np.minimum(veins, 2) + 0.05 * _noise(rng, 40, 140, 0.0) - 0.3 * grout)
    if family == "carpet":
        blotch = _noise(rng, 3, 25, 1.2)
        pile = _noise(rng, 50, 160, 0.0)
        loops = np.cos(2 * np.pi * u / 4) * np.cos(2 * np.pi * v / 4)
        return _unit(0.5 * blotch + 0.7 * pile + 0.25 * loops)
    if family == "mosaic":
        size = int(rng.choice([8, 16]))
        tone = _cells(rng, u, v, size, size, 0.15, 1.0)
        grout = np.maximum(_grout(u, size, 1.2), _grout(v, size, 1.2))
        return _unit(tone * (1 - 0.6 * grout) + 0.05 * _noise(rng, 30, 140, 0.0))
    raise ValueError(family)


def _furniture(family: str, rng: np.random.Generator) -> np.ndarray:
    u, v = _grid()
    if family == "wood":
        grain = _noise(rng, 4, 150, 0.8, aniso=(8.0, 1.0))
        boards = _grout(v, 32, 1.2)
        return _unit(grain - 0.8 * boards + 0.15 * _noise(rng, 30, 120, 0.0))
    if family == "fabric":
        weave = np.cos(np.pi * u / 2) * np.cos(np.pi * v / 2)
        return _unit(0.4 * weave + 0.8 * _noise(rng, 40, 160, 0.0) + 0.5 * _noise(rng, 4, 30, 1.0))
    if family == "panel":
        seams = np.maximum(_grout(u, 64, 1.5), _grout(v, 48, 1.5))
        return _unit(0.35 * _noise(rng, 8, 140, 0.3) - 1.2 * seams)
    if family == "foliage":
        leaves = _noise(rng, 12, 60, 0.5)
        return _unit(np.tanh(1.5 * leaves) + 0.3 * _noise(rng, 60, 160, 0.0))
    raise ValueError(family)


def _ceiling(rng: np.random.Generator) -> np.ndarray:
    u, v = _grid()
    panels = np.maximum(_grout(u, 64, 1.0), _grout(v, 64, 1.0))
    return _unit(0.6 * _noise(rng, 20, 150, 0.4) - 1.0 * panels)


def _mips(img: np.ndarray) -> list[np.ndarray]:
    out = [img]
    while out[-1].shape[0] > 1:
        a = out[-1]
        out.append(0.25 * (a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]))
    return out


@functools.cache
def texture_bank() -> TextureBank:
    """The benchmark's texture catalogue (deterministic; built once per process, ~0.2 s)."""
    rng = np.random.default_rng(_BANK_SEED)
    images: list[np.ndarray] = []
    names: list[str] = []
    for fam in WALL_FAMILIES:
        for k in range(VARIANTS):
            images.append(_wall(fam, rng))
            names.append(f"wall/{fam}/{k}")
    for fam in FLOOR_FAMILIES:
        for k in range(VARIANTS):
            images.append(_floor(fam, rng))
            names.append(f"floor/{fam}/{k}")
    for fam in FURNITURE_FAMILIES:
        images.append(_furniture(fam, rng))
        names.append(f"furniture/{fam}")
    images.append(_ceiling(rng))
    names.append("ceiling")
    sizes = [(TEXTURE_SIZE >> lv) ** 2 for lv in range(LEVELS)]
    offsets = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    texels = np.empty((len(images), int(sum(sizes))), dtype=np.uint8)
    for t, img in enumerate(images):
        for lv, m in enumerate(_mips(img * 255.0)):
            texels[t, offsets[lv] : offsets[lv] + sizes[lv]] = np.clip(np.round(m), 0, 255).astype(np.uint8).ravel()
    texels.setflags(write=False)
    return TextureBank(texels=texels, offsets=offsets, names=tuple(names))


# ----------------------------------------------------------------------------- scene materials

def _tint(colour, factor) -> list[float]:
    return [float(min(255.0, max(0.0, c * factor))) for c in colour]


def _accent(colour) -> tuple[float, float, float]:
    """A darker, hue-rotated partner colour for two-tone wallpapers and floors."""
    r, g, b = colour
    return (0.45 * r + 0.25 * b, 0.45 * g + 0.25 * r, 0.45 * b + 0.25 * g)


# (dark factor, bright factor, use accent for the dark tone)
_WALL_TONES = {"plaster": (0.66, 1.08, False), "wallpaper": (0.0, 1.05, True), "tiles": (0.55, 1.1, False),
               "damask": (0.0, 1.02, True)}
_FLOOR_TONES = {"planks": (0.5, 1.15, False), "checker": (0.35, 1.3, False), "carpet": (0.6, 1.2, False),
                "mosaic": (0.0, 1.25, True)}


def _material(rng, bank: TextureBank, name: str, lo, hi, kind: int, wall: int) -> tuple[list[float], list[int]]:
    scale = TEXELS_PER_M * float(2.0 ** rng.uniform(-0.25, 0.25))
    off = rng.uniform(0.0, TEXTURE_SIZE, size=2)
    return [*lo, *hi, scale, float(off[0]), float(off[1])], [bank.index(name), kind, wall]


def _toned(colour, tones) -> tuple[list[float], list[float]]:
    dark, bright, accent = tones
    lo = list(_accent(colour)) if accent else _tint(colour, dark)
    return lo, _tint(colour, bright)


@functools.lru_cache(maxsize=192)
def scene_materials(scene: Scene) -> Materials:
    """The scene's materials (a pure function of the scene; cached per scene object)."""
    bank = texture_bank()
    n_rooms = len(scene.rooms)
    floats: list[list[float]] = []
    ints: list[list[int]] = []

    def add(entry):
        floats.append(entry[0])
        ints.append(entry[1])

    def rng_for(*salt: int) -> np.random.Generator:
        return np.random.default_rng([scene.seed & (2**63 - 1), *salt])

    for room in scene.rooms:
        rng = rng_for(1, room.index)
        fam = WALL_FAMILIES[room.wall_pattern % len(WALL_FAMILIES)]
        lo, hi = _toned(room.wall_colour, _WALL_TONES[fam])
        add(_material(rng, bank, f"wall/{fam}/{int(rng.integers(VARIANTS))}", lo, hi, KIND_WALL, -1))
    for room in scene.rooms:
        rng = rng_for(2, room.index)
        fam = FLOOR_FAMILIES[room.floor_pattern % len(FLOOR_FAMILIES)]
        lo, hi = _toned(room.floor_colour, _FLOOR_TONES[fam])
        add(_material(rng, bank, f"floor/{fam}/{int(rng.integers(VARIANTS))}", lo, hi, KIND_FLOOR, room.index))
    default_wall, default_floor, ceiling = 2 * n_rooms, 2 * n_rooms + 1, 2 * n_rooms + 2
    rng = rng_for(3)
    add(_material(rng, bank, "wall/plaster/0", _tint((200, 200, 195), 0.78), _tint((200, 200, 195), 1.05),
                  KIND_WALL, -1))
    add(_material(rng, bank, "floor/carpet/0", _tint((120, 115, 110), 0.6), _tint((120, 115, 110), 1.2),
                  KIND_FLOOR, default_wall))
    add(_material(rng, bank, "ceiling", [214.0, 213.0, 208.0], [240.0, 240.0, 236.0], KIND_CEILING, -1))
    for lm in scene.landmarks:
        rng = rng_for(4, lm.index)
        colour = COLOURS[lm.colour]
        fam = FURNITURE_FAMILY.get(lm.category, "wood")
        add(_material(rng, bank, f"furniture/{fam}", _tint(colour, 0.84), _tint(colour, 1.04), KIND_FURNITURE,
                      lm.room if 0 <= lm.room < n_rooms else default_wall))

    cell = np.full(scene.shape, -1, dtype=np.int32)
    free = scene.height < WALL_HEIGHT_M - 1e-4
    rooms_ok = free & (scene.room_map >= 0)
    cell[rooms_ok] = n_rooms + scene.room_map[rooms_ok].astype(np.int32)
    cell[free & (scene.room_map < 0)] = default_floor
    lm_cells = free & (scene.landmark_map >= 0)
    cell[lm_cells] = 2 * n_rooms + 3 + scene.landmark_map[lm_cells].astype(np.int32)

    dist = ndimage.distance_transform_edt(scene.height <= 0.0) * scene.resolution
    ao = (1.0 - 0.38 * np.exp(-dist / 0.22)).astype(np.float32)
    for a in (cell, ao):
        a.setflags(write=False)
    return Materials(
        floats=np.asarray(floats, dtype=np.float32),
        ints=np.asarray(ints, dtype=np.int32),
        cell=cell,
        ao=ao,
        default_wall=default_wall,
        default_floor=default_floor,
        ceiling=ceiling,
    )
