"""Arrow schemas of the shard tables, readable by pyarrow, pandas, polars and DuckDB alike."""

from __future__ import annotations

import pyarrow as pa

from .format import with_schema_metadata

POSE = pa.list_(pa.float64(), 3)
XY = pa.list_(pa.float64(), 2)

EPISODES = pa.schema(
    [
        pa.field("episode_index", pa.int64(), nullable=False),  # the global task id
        pa.field("episode_id", pa.string(), nullable=False),
        pa.field("scene_id", pa.string(), nullable=False),
        pa.field("map_hash", pa.string(), nullable=False),
        pa.field("instruction", pa.string(), nullable=False),
        pa.field("start", POSE, nullable=False),  # world x, y, yaw
        pa.field("goal", XY, nullable=False),
        pa.field("geodesic_m", pa.float64(), nullable=False),
        pa.field("path_length_m", pa.float64(), nullable=False),
        pa.field("num_frames", pa.int32(), nullable=False),
        pa.field("route", pa.list_(XY), nullable=False),  # the expert's resampled world positions
    ]
)

FRAMES = pa.schema(
    [
        pa.field("episode_index", pa.int64(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("pose", POSE, nullable=False),  # world camera pose (x, y, yaw) of this frame
        pa.field("image", pa.binary(), nullable=False),  # encoded RGB (meta/info.json: image.format)
        pa.field("depth", pa.binary(), nullable=False),  # raw little-endian uint16 millimetres along the optical axis, H x W
    ]
)


def episodes_schema(kind: str) -> pa.Schema:
    return with_schema_metadata(EPISODES, kind)


def frames_schema(kind: str) -> pa.Schema:
    return with_schema_metadata(FRAMES, kind)
