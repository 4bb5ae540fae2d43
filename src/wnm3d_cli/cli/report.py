"""`wnm3d report`: the paper's two tables, figures and a JSON summary of a run folder."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer


def report(
    run_dir: Path = typer.Argument(..., help="Run folder (runs/<recipe>/ with results/ and ckpt/)."),
    out: Optional[Path] = typer.Option(
        None, "--out", help="Report file (default: RUN_DIR/results/REPORT.md); summary.json and figures/ go beside it."
    ),
    recipe: Optional[str] = typer.Option(
        None, "--recipe", help="Recipe for the trajectory maps (default: the one the evaluations name)."
    ),
) -> None:
    """Write REPORT.md (Table 1, Table 2, training and Stage-III tables), summary.json and PNG figures."""
    from rich.console import Console

    from ..outputs import output_folder
    from ..report.build import write_report

    if not run_dir.is_dir():
        from ..errors import UserError

        raise UserError(f"run folder not found: {run_dir}")
    with output_folder(out.parent if out is not None else run_dir / "results", "--out"):  # one report at a time
        result = write_report(run_dir, out, recipe)
    console = Console()
    for path in result.figures:
        console.print(f"wrote {path}")
    console.print(f"wrote {result.summary}")
    console.print(f"wrote {result.report}")
    if result.missing:
        console.print(f"{len(result.missing)} piece(s) not run yet show as '-' (listed under Notes)")


def register(app: typer.Typer) -> None:
    app.command("report")(report)
