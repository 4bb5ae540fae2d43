"""Stage-I data: A*-expert demonstrations rendered along the expert's resampled trajectory.

Each task id maps to one training task on a seen scene (never an evaluation episode). The expert
plans, the trajectory is rendered at the backbone resolution with depth and camera pose (what
`pretrain-geo` needs), and the frames are encoded once. The action targets are not stored: the
loader derives them from the stored poses at whichever replanning time it samples.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from ..recipe import Recipe
from ..sim.episodes import training_task
from ..sim.render import Camera, Renderer
from ..sim.scene import load_scene
from . import schema
from .images import encode_depth_batch, encode_rgb_batch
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
        frame_episode, frame_index, frame_pose, images, depths = [], [], [], [], []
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
            frame_episode.append(np.full(len(poses), task_id, dtype=np.int64))
            frame_index.append(np.arange(len(poses), dtype=np.int32))
            frame_pose.append(poses)
            images.extend(encode_rgb_batch(out.rgb, recipe.data.image_format, recipe.data.jpeg_quality))
            depths.extend(encode_depth_batch(out.depth))
        pose_flat = pa.array(np.concatenate(frame_pose).reshape(-1), type=pa.float64())
        frames = pa.Table.from_arrays(
            [
                pa.array(np.concatenate(frame_episode)),
                pa.array(np.concatenate(frame_index)),
                pa.FixedSizeListArray.from_arrays(pose_flat, 3),
                pa.array(images, type=pa.binary()),
                pa.array(depths, type=pa.binary()),
            ],
            schema=schema.frames_schema(KIND),
        )
        return {
            "episodes": pa.Table.from_pydict(episodes, schema=schema.episodes_schema(KIND)),
            "frames": frames,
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
