"""Helpers shared by the command modules (the only place that reads the process environment)."""

from __future__ import annotations

import os

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ..errors import UserError

console = Console(stderr=True)


def distributed_selection(shard_index: int | None, num_shards: int | None) -> tuple[int, int]:
    """Flags win; otherwise torchrun's RANK / WORLD_SIZE; otherwise the single shard set (0 of 1)."""
    if (shard_index is None) != (num_shards is None):
        raise UserError("--shard-index and --num-shards must be given together")
    if shard_index is not None:
        return shard_index, num_shards
    try:
        return int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        raise UserError("RANK and WORLD_SIZE must be integers") from None


def progress() -> Progress:
    return Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        console=console,
        transient=False,
    )
