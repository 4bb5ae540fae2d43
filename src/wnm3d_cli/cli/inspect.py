"""`wnm3d inspect`: summarise a dataset folder (and draw a contact sheet of its frames)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table


def inspect(
    folder: Path = typer.Argument(..., help="Dataset folder (e.g. runs/smoke/data/astar)."),
    contact_sheet: Optional[Path] = typer.Option(None, "--contact-sheet", help="Write a PNG grid of sampled frames."),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as one JSON object."),
    seed: int = typer.Option(0, "--seed", help="Which frames the contact sheet samples."),
) -> None:
    """Counts, bytes, action statistics and schema of a dataset."""
    from PIL import Image

    from ..data.reader import DatasetReader
    from ..data.summary import contact_sheet as draw_sheet
    from ..data.summary import summarize
    from ..io import atomic_path

    from ..outputs import output_file

    if contact_sheet is not None:
        output_file(contact_sheet, "--contact-sheet")
    reader = DatasetReader(folder)
    summary = summarize(reader)
    if as_json:
        print(json.dumps(summary, sort_keys=True))
    else:
        console = Console()
        table = Table(title=f"{folder} ({summary['kind']}, schema v{summary['schema_version']}, recipe {summary['recipe']})")
        table.add_column("what")
        table.add_column("value")
        for key in ("episodes", "frames", "shards", "frames_per_episode"):
            table.add_row(key, f"{summary[key]:g}" if isinstance(summary[key], float) else str(summary[key]))
        table.add_row("size", f"{summary['bytes'] / 1e6:.2f} MB ({summary['bytes_per_frame'] / 1e3:.2f} kB/frame)")
        table.add_row("image", json.dumps(summary["image"]))
        pl = summary["path_length_m"]
        table.add_row("path length (m)", f"mean {pl['mean']:.2f}, min {pl['min']:.2f}, max {pl['max']:.2f}")
        stats = summary["action_stats"] or {}
        for key in ("q01", "q99", "mean", "std"):
            if key in stats:
                table.add_row(f"x4 action {key} (dx, dy, dyaw)", ", ".join(f"{v:+.4f}" for v in stats[key]))
        for name, fields in summary["schemas"].items():
            table.add_row(f"{name} schema", ", ".join(f"{k}: {v}" for k, v in fields.items()))
        console.print(table)
    if contact_sheet is not None:
        image = draw_sheet(reader, seed=seed)
        with atomic_path(contact_sheet) as tmp:
            Image.fromarray(image).save(tmp, format="PNG")
        Console(stderr=True).print(f"wrote {contact_sheet}")


def register(app: typer.Typer) -> None:
    app.command("inspect")(inspect)
