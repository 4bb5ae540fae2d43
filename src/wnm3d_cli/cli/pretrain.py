"""`wnm3d pretrain-vae` / `wnm3d pretrain-geo`: the embedded default's frozen encoders."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from ..recipe import load_recipe
from ._common import console, progress, require_one_process, writes_output


def _run(module: str, data: Path, out: Path, recipe: str) -> None:
    from ..train.pretrain_run import pretrain, pretrained_metrics

    require_one_process(f"pretrain-{'vae' if module == 'vae' else 'geo'}")
    r = load_recipe(recipe)
    steps = (r.model.vae if module == "vae" else r.model.geometry).pretrain_steps
    with progress() as bar:
        task = bar.add_task(f"pretrain-{'vae' if module == 'vae' else 'geo'}", total=steps)
        metrics = pretrain(module, r, data, out, on_step=lambda step, terms: bar.update(task, completed=step))
    if metrics is None:
        console.print(f"{out}: already trained; nothing to do")
        metrics = pretrained_metrics(out / "final")
    print(json.dumps({"module": module, "out": str(out), "heldout": metrics}, sort_keys=True))


@writes_output(ranks="main")
def pretrain_vae(
    data: Path = typer.Option(..., "--data", help="A* dataset (from collect-astar)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint folder, e.g. ckpt/vae."),
    recipe: str = typer.Option("smoke", "--recipe", help="Recipe file or bundled name."),
) -> None:
    """Train the embedded causal video VAE and report held-out PSNR / SSIM; it is frozen afterwards."""
    _run("vae", data, out, recipe)


@writes_output(ranks="main")
def pretrain_geo(
    data: Path = typer.Option(..., "--data", help="A* dataset (from collect-astar)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint folder, e.g. ckpt/geometry."),
    recipe: str = typer.Option("smoke", "--recipe", help="Recipe file or bundled name."),
) -> None:
    """Train the embedded geometry encoder on simulator depth and pose; report held-out AbsRel and pose error."""
    _run("geometry", data, out, recipe)


def register(app: typer.Typer) -> None:
    app.command("pretrain-vae")(pretrain_vae)
    app.command("pretrain-geo")(pretrain_geo)
