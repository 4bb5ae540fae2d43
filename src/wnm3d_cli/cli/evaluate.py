"""`wnm3d evaluate`: closed-loop evaluation of an agent on an official split."""

from __future__ import annotations

from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn
from rich.table import Table

from ..recipe import load_recipe
from ..rollout.agents import AGENTS
from ..rollout.evaluation import EPISODES_FILE, METRICS_FILE, evaluate as run_evaluation, plan_evaluation


def evaluate(
    agent: str = typer.Option(..., "--agent", help=f"Agent to evaluate: {', '.join(AGENTS)}."),
    split: str = typer.Option("seen", "--split", help="Official split: seen or unseen."),
    seed: Optional[int] = typer.Option(None, "--seed", help="Inference seed (default: the recipe's eval.seed, 1140)."),
    episodes: Optional[int] = typer.Option(
        None, "--episodes", help="Evaluate the first N episodes of the split (default: the recipe's count)."
    ),
    recipe: str = typer.Option("smoke", "--recipe", help="Recipe file or bundled name."),
    out: str = typer.Option(..., "--out", help="Results folder: episodes.jsonl, metrics.json (resumes)."),
    shard_index: int = typer.Option(0, "--shard-index", help="This worker's shard (episodes i with i % num_shards == index)."),
    num_shards: int = typer.Option(1, "--num-shards", help="Number of workers sharing --out."),
) -> None:
    """Run an agent closed loop on the frozen episodes and report TL, NE, OS, SR and SPL."""
    resolved = load_recipe(recipe)
    plan = plan_evaluation(
        out, agent, split, resolved.eval.seed if seed is None else seed, resolved,
        episodes=episodes, shard_index=shard_index, num_shards=num_shards,
    )
    err = Console(stderr=True)
    with Progress(
        TextColumn(f"[bold]{agent}[/] on {split}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
        TimeRemainingColumn(), console=err, transient=False,
    ) as progress:
        task = progress.add_task("episodes", total=len(plan.mine()))
        progress.update(task, completed=0)

        def advance(log, finished: int, total: int) -> None:
            progress.update(task, completed=finished)

        result = run_evaluation(plan, on_episode=advance)
        progress.update(task, completed=len(plan.mine()))
    console = Console()
    if result.metrics is None:
        console.print(
            f"shard {shard_index}/{num_shards} done: {result.logged} of {result.requested} episodes logged in "
            f"{plan.out / EPISODES_FILE}; {METRICS_FILE} is written when every shard has finished"
        )
        return
    m = result.metrics
    table = Table(title=f"{agent} on {split} (seed {plan.seed}, recipe {resolved.name}, {m['episodes']} episodes)")
    for col in ("TL (m)", "NE (m)", "OS (%)", "SR (%)", "SPL (%)"):
        table.add_column(col, justify="right")
    table.add_row(_fmt(m["TL"]), _fmt(m["NE"]), _fmt(m["OS"], 100), _fmt(m["SR"], 100), _fmt(m["SPL"], 100))
    console.print(table)
    if m.get("note"):
        console.print(f"note: {m['note']}")
    console.print(f"wrote {plan.out / METRICS_FILE}")


def _fmt(value, scale: float = 1.0) -> str:
    if value is None:  # no scoreable episode (every goal unreachable)
        return "n/a"
    return f"{scale * value:.1f}" if scale != 1.0 else f"{value:.2f}"


def register(app: typer.Typer) -> None:
    app.command("evaluate")(evaluate)
