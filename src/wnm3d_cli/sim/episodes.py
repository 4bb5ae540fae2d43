"""Navigation episodes: the frozen official splits and the training-task sampler.

An episode is a start pose, a goal, the geodesic start-goal distance and an instruction; the
route is not stored but recomputed by the deterministic expert (:meth:`Episode.plan`). Every
episode is a pure function of (benchmark version, namespace, index) through a hashed seed, so a
split can be regenerated row for row; the official files under ``splits/`` are nevertheless
frozen and checksummed, so that a change anywhere upstream (scene generator, expert, instruction
wording) shows up as a failing checksum instead of silently moving the benchmark.

Lengths: each index aims at a target geodesic length from a golden-ratio sequence over
[4, 15] m, so every prefix of a split (the first 8, 100 or 1000 episodes) spreads evenly from a
few metres to about 15 m, like Room-to-Room paths; the minimum stays clearly above the 3 m
success distance.
"""

from __future__ import annotations

import functools
import gzip
import hashlib
import io
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Iterable, Sequence

import numpy as np
from scipy import ndimage

from ..errors import UserError
from ..recipe import ExpertConfig
from .geometry import pixel_to_world
from .instructions import generate_instruction
from .scene import AGENT_DILATION_PX, BENCHMARK_VERSION, Scene, load_scene, scene_ids

if TYPE_CHECKING:  # the expert imports the simulator, not the other way round at import time
    from ..expert import ExpertPlan

SPLITS = {"seen": ("seen", 1000), "unseen": ("unseen", 5000)}  # split -> (scene set, episodes)
TRAIN_SPLIT = "train"
LENGTH_RANGE_M = (4.0, 15.0)
LENGTH_WINDOW_M = 0.6  # accept goals this close to the target length (widened on retries)
GOAL_LANDMARK_M = 1.2  # goals this close to a landmark are preferred (the stop can be described)
LANDMARK_PREFERENCE = 6.0  # sampling weight of such goals relative to others
ATTEMPTS = 24
COINCIDE_M = 1.0  # a training task this close (start and goal) to an evaluation episode coincides
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0
_SPLIT_DIR = "splits"


@dataclass(frozen=True)
class Episode:
    episode_id: str
    split: str
    scene_id: str
    start: tuple[float, float, float]  # x, y, yaw
    goal: tuple[float, float]
    geodesic_m: float  # geodesic start-goal distance on the execution (4-px dilated) map
    instruction: str

    @property
    def index(self) -> int:
        return int(self.episode_id.rsplit("-", 1)[1])

    def scene(self) -> Scene:
        return load_scene(self.scene_id)

    def plan(self, cfg: ExpertConfig | None = None) -> "ExpertPlan":
        """The expert route of this episode, recomputed (and cached) from the start pose."""
        return _plan(self, cfg or ExpertConfig())

    def to_row(self) -> dict:
        return {
            "episode_id": self.episode_id,
            "split": self.split,
            "scene_id": self.scene_id,
            "start": list(self.start),
            "goal": list(self.goal),
            "geodesic_m": self.geodesic_m,
            "instruction": self.instruction,
        }

    @classmethod
    def from_row(cls, row: dict) -> "Episode":
        return cls(
            episode_id=str(row["episode_id"]),
            split=str(row["split"]),
            scene_id=str(row["scene_id"]),
            start=tuple(float(v) for v in row["start"]),  # type: ignore[arg-type]
            goal=tuple(float(v) for v in row["goal"]),  # type: ignore[arg-type]
            geodesic_m=float(row["geodesic_m"]),
            instruction=str(row["instruction"]),
        )


@functools.lru_cache(maxsize=128)
def _plan(episode: Episode, cfg: ExpertConfig) -> "ExpertPlan":
    from ..expert import plan_expert

    return plan_expert(episode.scene(), episode.start[:2], episode.goal, cfg, start_yaw=episode.start[2])


# ---------------------------------------------------------------------------------------------
# generation


def _seed(namespace: str, index: int, attempt: int = 0) -> int:
    digest = hashlib.sha256(f"{BENCHMARK_VERSION}/episodes/{namespace}/{index}/{attempt}".encode()).digest()
    return int.from_bytes(digest[:8], "little")


def target_length(index: int) -> float:
    """The geodesic length episode `index` aims at: a low-discrepancy sweep of LENGTH_RANGE_M."""
    lo, hi = LENGTH_RANGE_M
    return lo + (hi - lo) * ((0.5 + index * _GOLDEN) % 1.0)


@functools.lru_cache(maxsize=256)
def _candidates(scene_id: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Free cells (rows, cols) of the execution map inside rooms, and their goal-sampling weight."""
    scene = load_scene(scene_id)
    free = ~scene.dilated_occupancy(AGENT_DILATION_PX) & (scene.room_map >= 0)
    rc = np.argwhere(free)
    near = ndimage.distance_transform_edt(scene.landmark_map < 0) * scene.resolution <= GOAL_LANDMARK_M
    weight = np.where(near[rc[:, 0], rc[:, 1]], LANDMARK_PREFERENCE, 1.0)
    xy = pixel_to_world(rc, scene.resolution)
    return rc, xy, weight


def _round_pose(xy, yaw=None):
    out = [round(float(v), 4) for v in xy]
    if yaw is not None:
        out.append(round(float(yaw), 4))
    return tuple(out)


def sample_episode(scene_id: str, split: str, episode_id: str, namespace: str, index: int,
                   attempt: int = 0) -> Episode:
    """The episode of a (namespace, index) seed in `scene_id`; deterministic, independent of order."""
    from ..expert import Unreachable, geodesic_field, plan_expert

    scene = load_scene(scene_id)
    rc, xy, weight = _candidates(scene_id)
    lo, hi = LENGTH_RANGE_M
    target = target_length(index)
    cfg = ExpertConfig()
    rng = np.random.default_rng(_seed(namespace, index, attempt))
    for trial in range(ATTEMPTS):
        window = LENGTH_WINDOW_M * (1 + trial // 3)  # a small scene may lack pairs at exactly this length
        # the goal first (preferring cells by a landmark), then a start at the target distance from it:
        # one geodesic sweep per trial, and it is the very field the metrics measure NE and SPL with
        goal_xy = xy[int(rng.choice(len(xy), p=weight / weight.sum()))]
        goal = _round_pose(goal_xy)
        field = geodesic_field(scene, goal, dilation_px=AGENT_DILATION_PX)
        to_goal = field.values[rc[:, 0], rc[:, 1]]
        ok = np.isfinite(to_goal) & (np.abs(to_goal - target) <= window)
        ok &= (to_goal >= lo + 0.1) & (to_goal <= hi - 0.1)
        if not ok.any():
            continue
        choices = np.flatnonzero(ok)
        start = _round_pose(xy[int(choices[int(rng.integers(len(choices)))])], rng.uniform(-np.pi, np.pi))
        geodesic = float(field.distance(np.asarray(start[:2])))
        if not (lo <= geodesic <= hi):
            continue
        try:
            plan = plan_expert(scene, start[:2], goal, cfg, start_yaw=start[2])
        except Unreachable:
            continue
        instruction = generate_instruction(scene, plan.route, start[2], rng)
        return Episode(episode_id, split, scene_id, start, goal, round(geodesic, 3), instruction)  # type: ignore[arg-type]
    raise RuntimeError(f"no episode found for {namespace}/{index} in {scene_id} after {ATTEMPTS} trials")


def generate_episode(split: str, index: int) -> Episode:
    """Episode `index` of an official split, exactly as stored in the frozen file."""
    scene_set, count = _split_spec(split)
    ids = scene_ids(scene_set)
    return sample_episode(ids[index % len(ids)], split, episode_id(split, index), f"split/{split}", index)


def episode_id(split: str, index: int) -> str:
    return f"{split}-{index:05d}"


def _split_spec(split: str) -> tuple[str, int]:
    if split not in SPLITS:
        raise UserError(f"unknown split {split!r}; expected one of {sorted(SPLITS)}")
    return SPLITS[split]


# ---------------------------------------------------------------------------------------------
# frozen split files


def encode_split(episodes: Iterable[Episode]) -> bytes:
    """The canonical (uncompressed) content of a split file: one sorted-key JSON line per episode."""
    lines = [json.dumps(ep.to_row(), sort_keys=True, separators=(",", ":"), ensure_ascii=True) for ep in episodes]
    return ("\n".join(lines) + "\n").encode()


def write_split_file(path: str | Path, episodes: Sequence[Episode]) -> str:
    """Write a split file (gzip without timestamp, so reruns give the same bytes); returns its checksum."""
    content = encode_split(episodes)
    buffer = io.BytesIO()
    with gzip.GzipFile(filename="", mode="wb", fileobj=buffer, mtime=0, compresslevel=9) as fh:
        fh.write(content)
    from ..io import atomic_write_bytes

    atomic_write_bytes(path, buffer.getvalue())
    return hashlib.sha256(content).hexdigest()


def _split_bytes(split: str) -> bytes:
    _split_spec(split)
    ref = resources.files(__package__).joinpath(_SPLIT_DIR, f"{split}.jsonl.gz")
    try:
        return gzip.decompress(ref.read_bytes())
    except FileNotFoundError:
        raise UserError(f"the frozen {split} split file is missing from the installation ({ref})") from None


def split_checksum(split: str) -> str:
    """sha256 of the canonical (decompressed) split content, independent of the zlib build."""
    return hashlib.sha256(_split_bytes(split)).hexdigest()


@functools.lru_cache(maxsize=4)
def _official(split: str) -> tuple[Episode, ...]:
    rows = [json.loads(line) for line in _split_bytes(split).decode().splitlines() if line]
    return tuple(Episode.from_row(r) for r in rows)


def official_split(split: str) -> list[Episode]:
    """The frozen episodes of `split` ('seen' or 'unseen'), in episode-id order."""
    return list(_official(split))


def split_path(split: str) -> Path:
    """Where the frozen file of `split` lives in the source tree (for regeneration)."""
    _split_spec(split)
    return Path(__file__).resolve().parent / _SPLIT_DIR / f"{split}.jsonl.gz"


def regenerate_split(split: str, count: int | None = None, workers: int = 1) -> list[Episode]:
    """Generate the first `count` episodes of an official split (all by default)."""
    _, total = _split_spec(split)
    indices = range(total if count is None else count)
    if workers <= 1:
        return [generate_episode(split, i) for i in indices]
    import multiprocessing as mp

    with mp.get_context("fork").Pool(workers) as pool:
        return pool.starmap(generate_episode, [(split, i) for i in indices], chunksize=16)


# ---------------------------------------------------------------------------------------------
# training tasks


def coincides(a: Episode, b: Episode, tolerance_m: float = COINCIDE_M) -> bool:
    """Same scene, starts within `tolerance_m` and goals within `tolerance_m` of each other."""
    if a.scene_id != b.scene_id:
        return False
    return (math.dist(a.start[:2], b.start[:2]) < tolerance_m) and (math.dist(a.goal, b.goal) < tolerance_m)


@functools.lru_cache(maxsize=1)
def _seen_by_scene() -> dict[str, tuple[Episode, ...]]:
    out: dict[str, list[Episode]] = {}
    for ep in official_split("seen"):
        out.setdefault(ep.scene_id, []).append(ep)
    return {k: tuple(v) for k, v in out.items()}


def training_task(index: int, seed: int) -> Episode:
    """Training task `index` of the task set `seed`: seen scenes, never coinciding with a seen-split episode."""
    if index < 0:
        raise UserError(f"training task index must be non-negative, got {index}")
    ids = scene_ids("seen")
    scene_id = ids[int(np.random.default_rng(_seed(f"train/{seed}/scene", index)).integers(len(ids)))]
    evaluation = _seen_by_scene().get(scene_id, ())
    for attempt in range(64):
        task = sample_episode(scene_id, TRAIN_SPLIT, f"{TRAIN_SPLIT}-{seed}-{index:06d}", f"train/{seed}", index, attempt)
        if not any(coincides(task, ep) for ep in evaluation):
            return task
    raise RuntimeError(f"training task {index} (seed {seed}) keeps coinciding with evaluation episodes")


def training_tasks(n: int, seed: int) -> list[Episode]:
    """The first `n` training tasks of task set `seed` (the same tasks whatever `n`)."""
    if n < 0:
        raise UserError(f"the number of training tasks must be non-negative, got {n}")
    return [training_task(i, seed) for i in range(n)]


def length_histogram(episodes: Sequence[Episode], edges: Sequence[float] = tuple(range(4, 16))) -> list[tuple[str, int]]:
    """Counts of geodesic lengths per bin, for reporting how a split is spread."""
    counts, _ = np.histogram([ep.geodesic_m for ep in episodes], bins=np.asarray(edges, dtype=float))
    return [(f"{edges[i]:g}-{edges[i + 1]:g} m", int(c)) for i, c in enumerate(counts)]


if __name__ == "__main__":  # python -m wnm3d_cli.sim.episodes [workers]: rewrite the frozen files
    import sys

    n_workers = int(sys.argv[1]) if len(sys.argv) > 1 else 2
    for name in SPLITS:
        eps = regenerate_split(name, workers=n_workers)
        digest = write_split_file(split_path(name), eps)
        print(name, len(eps), digest, length_histogram(eps))
