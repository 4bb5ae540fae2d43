"""`wnm3d bc-train`: the behaviour-cloning baseline on A* demonstrations (issue 21)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ..recipe import load_recipe
from ._common import at_least, console, progress, require_one_process, writes_output


@writes_output(ranks="main")
def bc_train(
    data: Path = typer.Option(..., "--data", help="A* demonstrations (from collect-astar)."),
    out: Path = typer.Option(..., "--out", help="Run folder (checkpoints step-*/ and final/, metrics.jsonl)."),
    recipe: str = typer.Option("smoke", "--recipe", help="Recipe file or bundled name (its \\[bc] section)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Total optimiser steps (default: the recipe's bc.steps)."),
    max_steps: Optional[int] = typer.Option(None, "--max-steps", help="Stop after this many steps (resume later)."),
) -> None:
    """Fit the bc action policy (MSE on the first block of normalised actions, per candidate, + BCE on STOP); resumes."""
    from ..train.bc import BcSettings, BcTrainer

    require_one_process("bc-train")
    at_least(1, steps=steps, max_steps=max_steps)
    r = load_recipe(recipe)
    trainer = BcTrainer(r, BcSettings(data=data, out=out, steps=steps, max_steps=max_steps))
    if trainer.open() < 0:
        console.print(f"{out}: already finished ({out / 'final'}); nothing to do")
        return
    with progress() as bar:
        task = bar.add_task("bc: decoding frames", total=None)
        final = trainer.run(
            on_episode=lambda done, total: bar.update(task, completed=done, total=total),
            on_step=lambda rec: bar.update(task, completed=rec["step"], total=trainer.total_steps,
                                           description=f"bc loss {rec['loss']:.4f}"),
        )
    console.print(f"{out}: {'finished' if final.exists() else 'stopped'} ({final if final.exists() else 'resume to continue'})")


def register(app: typer.Typer) -> None:
    app.command("bc-train")(bc_train)
