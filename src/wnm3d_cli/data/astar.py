"""Stage-I data: A*-expert demonstrations rendered along the expert's resampled trajectory.

Each task id maps to one training task on a seen scene (never an evaluation episode). The expert
plans, the trajectory is rendered at the backbone resolution with depth and camera pose (what
`pretrain-geo` needs), and the frames are encoded once. The action targets are not stored: the
loader derives them from the stored poses at whichever replanning time it samples.

A shard is produced task by task in five stages -- sampling, planning, rendering, encoding, tables
-- whose seconds a caller may collect (`produce_shard(..., timings=...)`, what the collection
benchmark prints). Rendering should dominate. Where the renderer has threads of its own (a
single-process run), the next task is sampled and planned on a helper thread while this one
renders and encodes: the expert kernels release the GIL, and the content cannot depend on it
(every stage is a pure function of the task id).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
import pyarrow as pa

from ..expert import ExpertPlan
from ..recipe import Recipe
from ..sim.render import FrameBuffers, render_threads
from ..tasks.benchmark import Benchmark, open_benchmark
from ..tasks.episodes import Episode
from . import schema
from .images import depth_mm, encode_rgb_batch
from .shards import ShardJob

KIND = "astar"
STAGES = ("sampling", "planning", "rendering", "encoding", "tables")


@dataclass(frozen=True)
class AstarProducer:
    """Picklable shard producer (it travels to spawn-started worker processes)."""

    recipe: Recipe

    def __call__(self, job: ShardJob) -> dict[str, pa.Table]:
        return produce_shard(self.recipe, job)


class _Clock:
    """Adds the seconds of each stage, as `timer` counts them, to `timings` (a no-op without one)."""

    def __init__(self, timings: dict[str, float] | None, timer: Callable[[], float] = time.perf_counter):
        self.timings = timings
        self.timer = timer

    @contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        if self.timings is None:
            yield
            return
        t0 = self.timer()
        try:
            yield
        finally:
            self.timings[stage] = self.timings.get(stage, 0.0) + self.timer() - t0


def produce_shard(recipe: Recipe, job: ShardJob, timings: dict[str, float] | None = None,
                  prefetch: bool | None = None, timer: Callable[[], float] = time.perf_counter) -> dict[str, pa.Table]:
    """The episodes and frames tables of tasks job.start..job.stop-1.

    `timings` (stage -> seconds) accumulates the time of each stage as `timer` counts it (wall
    clock by default; `time.process_time` counts CPU seconds, what the neighbours' load inflates
    least, and splits them per stage only without prefetch). `prefetch` overlaps planning the next
    task with rendering this one (default: when the renderer runs more than one thread).
    """
    clock = _Clock(timings, timer)
    bench = open_benchmark(recipe)
    if prefetch is None:
        prefetch = render_threads() > 1
    episodes: dict[str, list] = {f.name: [] for f in schema.EPISODES}
    frame_episode, frame_index, frame_pose, images, depths, routes = [], [], [], [], [], []
    buffers = FrameBuffers()  # each trajectory is encoded before the next is rendered into the same memory
    for task_id, task, plan in _planned(bench, recipe, range(job.start, job.stop), clock, prefetch):
        poses = np.column_stack([plan.points, plan.headings])
        scene = bench.scene(task.scene_id)
        with clock("rendering"):
            out = bench.renderer(scene, task, recipe.sim).render(poses, buffers)
        with clock("encoding"):
            images.extend(encode_rgb_batch(out.rgb, recipe.data.image_format, recipe.data.jpeg_quality))
            depths.append(depth_mm(out.depth))
        with clock("tables"):
            episodes["episode_index"].append(task_id)
            episodes["episode_id"].append(task.episode_id)
            episodes["scene_id"].append(scene.scene_id)
            episodes["map_hash"].append(scene.map_hash)
            episodes["instruction"].append(task.instruction)
            episodes["start"].append([float(v) for v in task.start])
            episodes["goal"].append([float(v) for v in task.goal])
            episodes["geodesic_m"].append(float(plan.geodesic_m))
            episodes["path_length_m"].append(float(plan.length_m))
            episodes["num_frames"].append(len(poses))
            routes.append(plan.points)
            frame_episode.append(np.full(len(poses), task_id, dtype=np.int64))
            frame_index.append(np.arange(len(poses), dtype=np.int32))
            frame_pose.append(poses)
    with clock("tables"):
        pose_flat = pa.array(np.concatenate(frame_pose).reshape(-1), type=pa.float64())
        frames = pa.Table.from_arrays(
            [
                pa.array(np.concatenate(frame_episode)),
                pa.array(np.concatenate(frame_index)),
                pa.FixedSizeListArray.from_arrays(pose_flat, 3),
                _variable_width_binary(images),
                pa.chunked_array([_fixed_width_binary(d) for d in depths], type=pa.binary()),  # no big copy
            ],
            schema=schema.frames_schema(KIND),
        )
        episodes["route"] = _xy_lists(routes)
        tables = {
            "episodes": pa.Table.from_pydict(episodes, schema=schema.episodes_schema(KIND)),
            "frames": frames,
        }
    return tables


def _plan_task(bench: Benchmark, recipe: Recipe, task_id: int, clock: _Clock):
    with clock("sampling"):
        task = bench.training_task(task_id)
    with clock("planning"):  # homes: the sampler's own plan, unless the recipe's expert differs from the default
        plan = bench.plan(task, recipe.expert)
    return task_id, task, plan


def _planned(bench: Benchmark, recipe: Recipe, task_ids: range, clock: _Clock,
             prefetch: bool) -> Iterator[tuple[int, Episode, ExpertPlan]]:
    """(task id, task, plan) in order; with `prefetch`, task i + 1 is planned while task i is used."""
    if not prefetch or len(task_ids) < 2:
        for task_id in task_ids:
            yield _plan_task(bench, recipe, task_id, clock)
        return
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="wnm3d-plan") as pool:
        ahead = pool.submit(_plan_task, bench, recipe, task_ids[0], clock)
        for nxt in list(task_ids[1:]) + [None]:
            current = ahead.result()
            if nxt is not None:
                ahead = pool.submit(_plan_task, bench, recipe, nxt, clock)
            yield current


def _xy_lists(polylines: list[np.ndarray]) -> pa.Array:
    """list<[x, y]> values straight from (K, 2) arrays (no Python floats; the same Arrow content)."""
    lengths = np.array([len(p) for p in polylines], dtype=np.int64)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    flat = np.concatenate(polylines).reshape(-1) if polylines else np.empty(0)
    xy = pa.FixedSizeListArray.from_arrays(pa.array(flat, type=pa.float64()), 2)
    return pa.ListArray.from_arrays(pa.array(offsets), xy, type=schema.EPISODES.field("route").type)


def _variable_width_binary(values: list[np.ndarray]) -> pa.Array:
    """A binary array of 1-D uint8 arrays (the encoder's buffers), joined into one buffer: the
    Arrow content of `pa.array([bytes(v) for v in values])` without a bytes object per value."""
    offsets = np.concatenate([[0], np.cumsum([len(v) for v in values], dtype=np.int64)])
    data = np.concatenate(values) if values else np.empty(0, dtype=np.uint8)
    return _binary_array(data, offsets)


def _fixed_width_binary(frames: np.ndarray) -> pa.Array:
    """A binary array with one value per leading row of `frames`, built over its buffer (no per-frame bytes)."""
    n = len(frames)
    width = frames[0].nbytes if n else 0
    data = np.ascontiguousarray(frames).view(np.uint8).reshape(-1)
    return _binary_array(data, np.arange(n + 1, dtype=np.int64) * width)


def _binary_array(data: np.ndarray, offsets: np.ndarray) -> pa.Array:
    """Arrow binary values data[offsets[i]:offsets[i + 1]] over the one buffer; a column past
    binary's 2 GiB offsets is built value by value instead (pyarrow chunks it)."""
    n = len(offsets) - 1
    if offsets[-1] >= 2**31:
        return pa.array([data[offsets[i] : offsets[i + 1]].tobytes() for i in range(n)], type=pa.binary())
    return pa.Array.from_buffers(pa.binary(), n, [None, pa.py_buffer(offsets.astype(np.int32)), pa.py_buffer(data)])


def warm_scene(recipe: Recipe, scene_id: str) -> None:
    """Build everything a homes task on `scene_id` needs once per process: sampling tables, dilations,
    render tables (the collection benchmark's warm-up)."""
    bench = open_benchmark(recipe)
    bench.prepare(scene_id)
    scene = bench.scene(scene_id)
    scene.dilated_occupancy(recipe.expert.plan_dilation_px)
    row, col = np.argwhere(~scene.dilated_occupancy(recipe.sim.agent_dilation_px))[0]
    pose = np.array([[(col + 0.5) * scene.resolution, (row + 0.5) * scene.resolution, 0.0]])
    bench.renderer(scene, None, recipe.sim).render(pose)


def image_info(recipe: Recipe) -> dict:
    return {
        "format": recipe.data.image_format,
        "quality": recipe.data.jpeg_quality if recipe.data.image_format == "jpeg" else None,
        "height": recipe.sim.height,
        "width": recipe.sim.width,
        "hfov_deg": recipe.sim.hfov_deg,
        "depth": "uint16-le-mm",
    }
