"""Stage-I data: A*-expert demonstrations rendered along the expert's resampled trajectory.

Each task id maps to one training task on a seen scene (never an evaluation episode). The expert
plans, the trajectory is rendered at the backbone resolution with depth and camera pose (what
`pretrain-geo` needs), and the frames are encoded once. The action targets are not stored: the
loader derives them from the stored poses at whichever replanning time it samples.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from ..recipe import Recipe
from ..sim.episodes import training_task
from ..sim.render import Camera, Renderer
from ..sim.scene import load_scene
from . import schema
from .images import encode_depth, encode_rgb
from .shards import ShardJob

KIND = "astar"


@dataclass(frozen=True)
class AstarProducer:
    """Picklable shard producer (it travels to spawn-started worker processes)."""

    recipe: Recipe

    def __call__(self, job: ShardJob) -> dict[str, pa.Table]:
        recipe = self.recipe
        camera = Camera.from_recipe(recipe.sim)
        episodes: dict[str, list] = {f.name: [] for f in schema.EPISODES}
        frames: dict[str, list] = {f.name: [] for f in schema.FRAMES}
        for task_id in range(job.start, job.stop):
            task = training_task(task_id, recipe.data.task_seed)
            scene = load_scene(task.scene_id)
            plan = task.plan(recipe.expert)
            poses = np.column_stack([plan.points, plan.headings])
            out = _renderer(scene.scene_id, camera).render(poses)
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
            episodes["route"].append(plan.points.tolist())
            for j, pose in enumerate(poses):
                frames["episode_index"].append(task_id)
                frames["frame_index"].append(j)
                frames["pose"].append(pose.tolist())
                frames["image"].append(encode_rgb(out.rgb[j], recipe.data.image_format, recipe.data.jpeg_quality))
                frames["depth"].append(encode_depth(out.depth[j]))
        return {
            "episodes": pa.Table.from_pydict(episodes, schema=schema.episodes_schema(KIND)),
            "frames": pa.Table.from_pydict(frames, schema=schema.frames_schema(KIND)),
        }


@functools.lru_cache(maxsize=256)
def _renderer(scene_id: str, camera: Camera) -> Renderer:
    """One renderer (texture tables) per scene and camera for the life of a worker process."""
    return Renderer(load_scene(scene_id), camera)


def image_info(recipe: Recipe) -> dict:
    return {
        "format": recipe.data.image_format,
        "quality": recipe.data.jpeg_quality if recipe.data.image_format == "jpeg" else None,
        "height": recipe.sim.height,
        "width": recipe.sim.width,
        "hfov_deg": recipe.sim.hfov_deg,
        "depth": "uint16-le-mm",
    }


def output_layout(folder: Path) -> list[Path]:
    return [folder / "meta", folder / "episodes", folder / "frames"]
