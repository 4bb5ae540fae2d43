"""What `wnm3d inspect` shows: counts, sizes, action statistics, schemas, and a contact sheet."""

from __future__ import annotations

import textwrap

import numpy as np
import pyarrow.parquet as pq
from PIL import Image, ImageDraw, ImageFont

from .format import shard_name
from .reader import DatasetReader


def summarize(reader: DatasetReader) -> dict:
    info = reader.info
    total_bytes = sum(s["bytes"] for s in reader.shards)
    frames = info["counts"]["frames"]
    episodes = info["counts"]["episodes"]
    lengths = np.asarray(reader.episodes.column("path_length_m").to_pylist() or [0.0])
    schemas = {}
    for table in ("episodes", "frames", "chunks"):
        path = reader.folder / table / shard_name(reader.shards[0]["index"]) if reader.shards else None
        if path is not None and path.exists():
            schemas[table] = {f.name: str(f.type) for f in pq.read_schema(path)}
    return {
        "folder": str(reader.folder),
        "kind": info["kind"],
        "schema_version": info["schema_version"],
        "recipe": info["recipe_name"],
        "data_recipe_hash": info["data_recipe_hash"],
        "episodes": episodes,
        "frames": frames,
        "shards": len(reader.shards),
        "bytes": total_bytes,
        "bytes_per_frame": total_bytes / max(frames, 1),
        "bytes_per_episode": total_bytes / max(episodes, 1),
        "frames_per_episode": frames / max(episodes, 1),
        "path_length_m": {"mean": float(lengths.mean()), "min": float(lengths.min()), "max": float(lengths.max())},
        "image": info["image"],
        "action_stats": reader.stats.get("action"),
        "schemas": schemas,
    }


CAPTION_MARGIN_PX = 4  # blank rows under the longest caption


def contact_sheet(reader: DatasetReader, count: int = 12, seed: int = 0, columns: int = 3) -> np.ndarray:
    """A grid of sampled frames, each captioned with its episode's whole instruction (the caption
    band is as tall as the longest caption needs)."""
    rng = np.random.default_rng(seed)
    ids = reader.episode_indices()
    picks = rng.choice(len(ids), size=min(count, len(ids)), replace=False) if ids else []
    h, w = reader.info["image"]["height"], reader.info["image"]["width"]
    scale = max(1, 256 // w)
    tile_w, tile_h = w * scale, h * scale
    font = ImageFont.load_default()
    measure = ImageDraw.Draw(Image.new("RGB", (1, 1)))
    tiles = []
    for i in picks:
        episode = ids[int(i)]
        row = reader.episode(episode)
        frame = int(rng.integers(0, row["num_frames"]))
        caption = f"ep {episode} t={frame}: " + row["instruction"]
        tiles.append((episode, frame, "\n".join(textwrap.wrap(caption, width=max(20, tile_w // 6)))))
    text_h = max((measure.multiline_textbbox((3, 2), text, font=font)[3] for *_, text in tiles), default=0)
    text_h += CAPTION_MARGIN_PX
    rows = (len(tiles) + columns - 1) // columns
    sheet = Image.new("RGB", (columns * tile_w, max(rows, 1) * (tile_h + text_h)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for n, (episode, frame, text) in enumerate(tiles):
        img = Image.fromarray(reader.rgb(episode, [frame])[0]).resize((tile_w, tile_h), Image.NEAREST)
        x, y = (n % columns) * tile_w, (n // columns) * (tile_h + text_h)
        sheet.paste(img, (x, y))
        draw.multiline_text((x + 3, y + tile_h + 2), text, fill=(0, 0, 0), font=font)
    return np.asarray(sheet)
