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


def require_one_process(command: str) -> None:
    """Refuse a launch under torchrun with several ranks for a command that has none to split over:
    every copy would train or fit the same thing and race to write one output."""
    _, world = distributed_selection(None, None)
    if world > 1:
        raise UserError(f"{command} runs as one process, but WORLD_SIZE is {world}; launch it without torchrun")


def training_processes():
    """This training process's place among torchrun's (one process when WORLD_SIZE is unset).

    On CUDA it also lets float32 matmuls and convolutions use TF32 (paper Appendix A.4)."""
    import torch

    from ..train.distributed import Distributed

    if torch.cuda.is_available():
        torch.backends.cuda.matmul.allow_tf32 = True
        torch.backends.cudnn.allow_tf32 = True
    _, world = distributed_selection(None, None)
    return Distributed.from_torchrun() if world > 1 else Distributed.single()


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
