"""`wnm3d scenes`: list the benchmark's scene sets or describe one scene."""

from __future__ import annotations

import json
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

from ..sim.levels import LEVELS, get_level, level_of_id
from ..sim.scene import load_scene, scene_ids


def scenes(
    split: str = typer.Option("seen", "--split", help="Scene set: seen or unseen."),
    level: str = typer.Option("full", "--level", help=f"Benchmark level: {', '.join(LEVELS)}."),
    scene: Optional[str] = typer.Option(None, "--scene", help="Describe one scene, e.g. seen-0003."),
    as_json: bool = typer.Option(False, "--json", help="Print JSON instead of a table."),
) -> None:
    """List and describe the procedural apartments of a scene set."""
    benchmark = (level_of_id(scene) if scene else get_level(level)).benchmark
    ids = [scene] if scene else scene_ids(split, level)
    described = [load_scene(s).describe() for s in ids]
    if as_json:
        for d in described:
            print(json.dumps(d))
        return
    table = Table(title=f"{benchmark} scenes ({scene or split})")
    for col in ("scene", "size (m)", "rooms", "doors", "landmarks", "free m²"):
        table.add_column(col)
    for d in described:
        table.add_row(
            d["scene"], "x".join(f"{v:g}" for v in d["size_m"]), ", ".join(d["rooms"]), str(d["doors"]),
            str(len(d["landmarks"])) if not scene else ", ".join(d["landmarks"]), f"{d['free_area_m2']:.1f}",
        )
    Console().print(table)


def register(app: typer.Typer) -> None:
    app.command("scenes")(scenes)
