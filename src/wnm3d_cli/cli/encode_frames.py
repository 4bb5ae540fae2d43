"""`wnm3d encode-frames`: cache the frozen encoders' per-frame outputs beside a dataset's shards."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..recipe import load_recipe
from ._common import console, progress, require_one_process


def encode_frames(
    data: Path = typer.Option(..., "--data", help="A* or DAgger dataset folder; the cache goes to DATA/encoded/."),
    vae: Path = typer.Option(..., "--vae", help="Pretrained embedded VAE (from pretrain-vae)."),
    geometry: Optional[Path] = typer.Option(None, "--geometry", help="Pretrained embedded geometry encoder "
                                            "(pretrain-geo); omit to cache the VAE windows only."),
    recipe: str = typer.Option("smoke", "--recipe", help="Recipe file or bundled name."),
    workers: int = typer.Option(1, "--workers", help="Worker processes; the content does not depend on it."),
) -> None:
    """Encode every frame once (VAE windows, per-view geometry) for sft to read instead of the encoders."""
    from ..data.encode_frames import plan_encoding, run_encoding

    require_one_process("encode-frames")  # it splits its shards over --workers, not over ranks
    r = load_recipe(recipe)
    plan = plan_encoding(data, r, vae, geometry)
    if plan.already_finished:
        console.print(f"{data}: frames already encoded; nothing to do")
        return
    with progress() as bar:
        task = bar.add_task("encode-frames", total=len(plan.shards),
                            completed=len(plan.shards) - len(plan.jobs))
        run_encoding(plan, workers, on_done=lambda shard, frames: bar.advance(task))
    folder = data / "encoded"
    size = sum(p.stat().st_size for p in folder.glob("shard-*.safetensors"))
    console.print(f"{folder}: {plan.frames} frames, {size / 1e6:.1f} MB ({size / max(plan.frames, 1) / 1e3:.1f} kB/frame)")


def register(app: typer.Typer) -> None:
    app.command("encode-frames")(encode_frames)
