"""`wnm3d fit-flow-ridge`: calibrate the flow-to-motion map of the flow-action reward."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Optional

import typer

from ._common import at_least, console, progress, require_one_process


def fit_flow_ridge(
    data: Path = typer.Option(..., "--data", help="Stage-III records (dagger) or an A* dataset folder."),
    out: Path = typer.Option(..., "--out", help="Ridge file to write (JSON)."),
    recipe: Optional[str] = typer.Option(
        None, "--recipe", help="Recipe file or bundled name (default: the one the data was collected with)."
    ),
    seed: Optional[int] = typer.Option(None, "--seed", help="Clip sampling seed (default: rewards.flow.calib_seed)."),
    train: Optional[int] = typer.Option(None, "--train", help="Training clips (default: rewards.flow.calib_train, 480)."),
    val: Optional[int] = typer.Option(None, "--val", help="Validation clips (default: rewards.flow.calib_val, 120)."),
) -> None:
    """Fit the ridge map from DIS-flow descriptors to block motion and report its validation agreement."""
    from rich.table import Table

    from ..data.format import read_json
    from ..data.reader import DatasetReader
    from ..errors import UserError
    from ..io import atomic_write_json
    from ..recipe import load_recipe
    from ..rewards.flow import ridge_document
    from ..rewards.flow_fit import fit_flow_ridge as fit

    from ..outputs import output_file

    require_one_process("fit-flow-ridge")
    output_file(out, "--out")
    at_least(1, train=train, val=val)
    if recipe is None:
        info = read_json(data / "meta" / "info.json", "dataset info") if (data / "meta").is_dir() else {}
        recipe = info.get("recipe_name")
        if not recipe:
            raise UserError(f"cannot tell which recipe {data} was collected with; pass --recipe")
    r = load_recipe(recipe)
    cfg = r.rewards.flow
    reader = DatasetReader(data, r, kinds=("astar", "dagger"))
    seed = cfg.calib_seed if seed is None else seed
    n_train = cfg.calib_train if train is None else train
    n_val = cfg.calib_val if val is None else val
    started = time.perf_counter()
    with progress() as bar:
        task = bar.add_task("fit-flow-ridge", total=n_train + n_val)
        result = fit(reader, r, seed, n_train, n_val, on_clip=lambda: bar.advance(task))
    elapsed = time.perf_counter() - started
    atomic_write_json(out, ridge_document(result.ridge, r, result.summary))
    table = Table(title=f"flow ridge on {data} ({reader.kind}, recipe {r.name}, seed {seed})")
    for col in ("clips", "translation cos", "shuffled cos", "constant cos", "positive ratio", "yaw sign acc"):
        table.add_column(col)
    for side in ("training", "validation"):
        m = result.summary[side]
        table.add_row(
            f"{side} {m['clips']}", _fmt(m["translation_cosine_mean"]), _fmt(m["shuffled_translation_cosine_mean"]),
            _fmt(m["constant_translation_cosine_mean"]), _fmt(m["positive_cosine_ratio"]), _fmt(m["yaw_sign_accuracy"]),
        )
    console.print(table)
    console.print(f"{out}: written in {elapsed:.1f} s ({1e3 * elapsed / (n_train + n_val):.0f} ms per clip)")


def _fmt(value) -> str:
    return "-" if value is None else f"{value:.3f}"


def register(app: typer.Typer) -> None:
    app.command("fit-flow-ridge")(fit_flow_ridge)
