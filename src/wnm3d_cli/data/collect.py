"""Driving a collection: folder checks, the shards this process owns, and finalising the metadata."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import pyarrow as pa

from ..errors import UserError
from ..io import atomic_write_json
from ..recipe import Recipe
from .format import info_for, manifest_for, prepare_output, read_parquet, shard_name
from .reader import compute_stats
from .shards import ShardJob, all_complete, clean, pending_jobs, run_jobs


@dataclass(frozen=True)
class ShardSelection:
    """Which shards this process produces: every `num_shards`-th starting at `shard_index`."""

    shard_index: int = 0
    num_shards: int = 1

    def __post_init__(self) -> None:
        if self.num_shards < 1 or not (0 <= self.shard_index < self.num_shards):
            raise UserError(
                f"--shard-index must be in [0, --num-shards), got {self.shard_index} of {self.num_shards}"
            )

    def __call__(self, index: int) -> bool:
        return index % self.num_shards == self.shard_index


@dataclass(frozen=True)
class CollectPlan:
    folder: Path
    manifest: dict[str, Any]
    jobs: list[ShardJob]
    already_finished: bool


# The least one task's shards take on disk: a short route's frames at a quarter of a byte per pixel
# (JPEG and millimetre depth together take 4-6 times that at 64x128). A request beyond the free space
# is refused before anything is planned: its shard list alone would not fit in memory.
MIN_FRAMES_PER_TASK = 8
MIN_BYTES_PER_PIXEL = 0.25


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB", "TB", "PB"):
        if n < 1000 or unit == "PB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1000
    return f"{n:.1f} PB"


def check_disk_room(folder: Path, recipe: Recipe, tasks: int) -> None:
    """Refuse a task count whose least size exceeds the free disk space (what is already collected counts as room)."""
    import shutil

    need = tasks * MIN_FRAMES_PER_TASK * recipe.sim.height * recipe.sim.width * MIN_BYTES_PER_PIXEL
    where = next((p for p in (folder, *folder.absolute().parents) if p.exists()), Path("/"))
    free = shutil.disk_usage(where).free
    if folder.is_dir():
        free += sum(p.stat().st_size for p in folder.glob("*/shard-*.parquet"))
    if need > free:
        raise UserError(f"--tasks {tasks} needs at least {_size(need)} of disk, and {where} has {_size(free)} free; "
                        f"ask for fewer tasks or free some space")


def plan_collection(
    folder: Path, kind: str, recipe: Recipe, tasks: int, selection: ShardSelection, extra: dict | None = None,
    workers: int = 1,
) -> CollectPlan:
    """Check the request (task count, disk room, workers) and the folder, then write the manifest:
    nothing is written before every check has passed."""
    if tasks <= 0:
        raise UserError(f"--tasks must be a positive number of tasks, got {tasks}")
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    if folder.exists() and not folder.is_dir():
        raise UserError(f"--out {folder} is a file, not a folder; give a folder path")
    check_disk_room(folder, recipe, tasks)
    manifest = manifest_for(
        kind,
        recipe,
        tasks,
        extra={
            "action_scale": recipe.model.action_scale,
            "horizon": recipe.model.blocks * recipe.model.actions_per_block,
            **(extra or {}),
        },
    )
    prepare_output(folder, manifest)
    finished = (folder / "meta" / "info.json").exists()
    if not finished:
        clean(folder, selection)  # only this shard set's leftovers: another set may be writing beside it
    jobs = [] if finished else pending_jobs(folder, manifest["shards"], selection)
    return CollectPlan(folder, manifest, jobs, finished)


def execute(plan: CollectPlan, produce: Callable[[ShardJob], dict[str, pa.Table]], workers: int,
            on_done: Callable[[ShardJob], None] = lambda job: None) -> None:
    if workers < 1:
        raise UserError(f"--workers must be at least 1, got {workers}")
    run_jobs(produce, plan.folder, plan.jobs, workers, on_done)


def finalize(plan: CollectPlan, image: dict[str, Any],
             stats: Callable[[Path, list[dict]], dict] | None = None,
             extra_info: dict[str, Any] | None = None) -> dict[str, Any] | None:
    """Write meta/stats.json then meta/info.json once every shard exists; None while some are missing.

    `stats(folder, shards)` replaces the default statistics (those of the stored trajectories):
    a DAgger dataset carries its policy's own, so its lineage keeps one normalisation.
    """
    folder, manifest = plan.folder, plan.manifest
    ranges = manifest["shards"]
    if plan.already_finished:
        return None
    if not all_complete(folder, ranges):
        return None
    shards, episodes, frames, chunks = [], 0, 0, None
    for i, (a, b) in enumerate(ranges):
        ep_path = folder / "episodes" / shard_name(i)
        n_ep = read_parquet(ep_path, columns=["episode_index"]).num_rows
        fr_path = folder / "frames" / shard_name(i)
        n_fr = read_parquet(fr_path, columns=["episode_index"]).num_rows if fr_path.exists() else 0
        size = sum(p.stat().st_size for p in (folder / t / shard_name(i) for t in ("episodes", "frames", "chunks")) if p.exists())
        shards.append({"index": i, "tasks": [a, b], "episodes": n_ep, "frames": n_fr, "bytes": size})
        episodes += n_ep
        frames += n_fr
        ch_path = folder / "chunks" / shard_name(i)
        if ch_path.exists():
            shards[-1]["chunks"] = read_parquet(ch_path, columns=["episode_index"]).num_rows
            chunks = (chunks or 0) + shards[-1]["chunks"]
    if stats is None:
        content = compute_stats(folder, shards, manifest["horizon"], manifest["action_scale"])
    else:
        content = stats(folder, shards)
    atomic_write_json(folder / "meta" / "stats.json", content)
    counts = {"episodes": episodes, "frames": frames, **({} if chunks is None else {"chunks": chunks})}
    info = info_for(manifest, counts, image, shards)
    info.update(extra_info or {})
    info["action_scale"] = manifest["action_scale"]
    info["horizon"] = manifest["horizon"]
    atomic_write_json(folder / "meta" / "info.json", info)
    return info
