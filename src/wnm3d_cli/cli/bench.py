"""`wnm3d bench`: speed figures of the simulator pieces (renderer, expert) on this machine.

Figures are medians of repeats so a neighbour's burst on a shared machine moves them less;
`frames_per_cpu_s` (frames per second of CPU time summed over threads) is reported beside the
wall-clock `fps` because it is what stays comparable on a loaded machine.
"""

from __future__ import annotations

import json
import os
import time
from typing import Optional

import numpy as np
import typer
from rich.table import Table

from ..errors import UserError
from ._common import console

bench_app = typer.Typer(help="Measure renderer and expert speed.", no_args_is_help=True, add_completion=False)


def _random_free_points(scene, n: int, rng: np.random.Generator, dilation_px: int) -> np.ndarray:
    width, height = scene.extent_m
    out = []
    for _ in range(200 * n):
        if len(out) == n:
            break
        x, y = rng.uniform(0.0, width), rng.uniform(0.0, height)
        if scene.is_free(x, y, dilation_px):
            out.append((x, y))
    if len(out) < n:
        raise UserError(f"could not sample {n} free points in {scene.scene_id}")
    return np.asarray(out)


def _load_average() -> float | None:
    try:
        return round(os.getloadavg()[0], 2)
    except OSError:
        return None


def measure_render(resolution: tuple[int, int] = (64, 128), batch: int = 64, repeats: int = 5, scenes: int = 4,
                   hfov_deg: float = 70.0, threads: int | None = None, min_seconds: float = 0.4, seed: int = 0) -> dict:
    """Frames per second of batched rendering of random valid poses spread over `scenes` seen scenes."""
    import numba

    from ..sim.render import Camera, render_many
    from ..sim.scene import AGENT_DILATION_PX, load_scene, scene_ids

    if batch < 1 or repeats < 1 or scenes < 1:
        raise UserError("--batch, --repeats and --scenes must be positive")
    if threads is not None:
        if not 1 <= threads <= numba.config.NUMBA_NUM_THREADS:
            raise UserError(f"--threads must be in 1..{numba.config.NUMBA_NUM_THREADS}, got {threads}")
        numba.set_num_threads(threads)
    camera = Camera(height=resolution[0], width=resolution[1], hfov_deg=hfov_deg)
    rng = np.random.default_rng(seed)
    ids = scene_ids("seen")[: min(scenes, batch)]
    items = []
    for k, sid in enumerate(ids):
        scene = load_scene(sid)
        count = batch // len(ids) + (1 if k < batch % len(ids) else 0)
        xy = _random_free_points(scene, count, rng, AGENT_DILATION_PX)
        items.append((scene, np.column_stack([xy, rng.uniform(-np.pi, np.pi, size=count)])))
    render_many(items, camera)  # JIT load / compile and scene tables, outside the timing
    fps, cpu_fps = [], []
    for _ in range(repeats):
        calls = 0
        wall0, cpu0 = time.perf_counter(), time.process_time()
        while True:
            render_many(items, camera)
            calls += 1
            wall = time.perf_counter() - wall0
            if wall >= min_seconds:
                break
        cpu = time.process_time() - cpu0
        fps.append(calls * batch / wall)
        cpu_fps.append(calls * batch / max(cpu, 1e-9))
    return {
        "bench": "render",
        "fps": round(float(np.median(fps)), 1),
        "frames_per_cpu_s": round(float(np.median(cpu_fps)), 1),
        "fps_repeats": [round(v, 1) for v in fps],
        "resolution": f"{resolution[0]}x{resolution[1]}",
        "batch": batch,
        "repeats": repeats,
        "threads": int(numba.get_num_threads()),
        "scenes": ids,
        "hfov_deg": hfov_deg,
        "load_average": _load_average(),
    }


def measure_expert(tasks: int = 24, scenes: int = 4, seed: int = 0, min_distance_m: float = 3.0, recipe=None) -> dict:
    """Seconds per task of the A* expert (search + smoothing + resampling) on random seen-scene tasks."""
    from ..expert import Unreachable, plan_expert
    from ..recipe import ExpertConfig
    from ..sim.scene import load_scene, scene_ids

    if tasks < 1 or scenes < 1:
        raise UserError("--tasks and --scenes must be positive")
    cfg = recipe.expert if recipe is not None else ExpertConfig()
    rng = np.random.default_rng(seed)
    ids = scene_ids("seen")[:scenes]
    jobs = []
    for k in range(tasks):
        scene = load_scene(ids[k % len(ids)])
        for _ in range(100):
            start, goal = _random_free_points(scene, 2, rng, cfg.plan_dilation_px)
            if np.linalg.norm(goal - start) >= min_distance_m:
                break
        jobs.append((scene, start, goal))
    warm_scene, warm_start, warm_goal = jobs[0]
    try:  # JIT compile outside the timing
        plan_expert(warm_scene, warm_start, warm_goal, cfg)
    except Unreachable:
        pass
    times, lengths, unreachable = [], [], 0
    for scene, start, goal in jobs:
        t0 = time.perf_counter()
        try:
            plan = plan_expert(scene, start, goal, cfg)
            lengths.append(plan.length_m)
        except Unreachable:
            unreachable += 1
        times.append(time.perf_counter() - t0)
    ms = np.asarray(times) * 1e3
    return {
        "bench": "expert",
        "tasks": tasks,
        "ms_per_task": round(float(np.median(ms)), 3),
        "ms_per_task_mean": round(float(ms.mean()), 3),
        "ms_per_task_p90": round(float(np.percentile(ms, 90)), 3),
        "tasks_per_s": round(float(len(ms) / max(ms.sum() / 1e3, 1e-9)), 1),
        "mean_route_m": round(float(np.mean(lengths)), 2) if lengths else None,
        "unreachable": unreachable,
        "scenes": ids,
        "load_average": _load_average(),
    }


def _show(result: dict, as_json: bool, title: str) -> None:
    if as_json:
        print(json.dumps(result))
        return
    table = Table(title=title)
    table.add_column("figure")
    table.add_column("value")
    for key, value in result.items():
        if key != "bench":
            table.add_row(key, ", ".join(map(str, value)) if isinstance(value, list) else str(value))
    console.print(table)


@bench_app.command("render")
def bench_render(
    resolution: str = typer.Option("64x128", "--resolution", help="HEIGHTxWIDTH."),
    batch: int = typer.Option(64, "--batch", help="Frames per render call."),
    repeats: int = typer.Option(5, "--repeats", help="Timed repeats; the median is reported."),
    scenes: int = typer.Option(4, "--scenes", help="Seen scenes the batch is spread over."),
    hfov: float = typer.Option(70.0, "--hfov", help="Horizontal field of view (degrees)."),
    threads: Optional[int] = typer.Option(None, "--threads", help="Render threads (default: all numba threads)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON line."),
) -> None:
    """Batched rendering speed (frames per second) at one resolution."""
    from ..sim.render import parse_resolution

    result = measure_render(parse_resolution(resolution), batch=batch, repeats=repeats, scenes=scenes,
                            hfov_deg=hfov, threads=threads)
    _show(result, as_json, f"render {result['resolution']} x {batch}")


@bench_app.command("expert")
def bench_expert(
    tasks: int = typer.Option(24, "--tasks", help="Random start/goal tasks to plan."),
    scenes: int = typer.Option(4, "--scenes", help="Seen scenes the tasks are spread over."),
    recipe: Optional[str] = typer.Option(None, "--recipe", help="Recipe whose expert settings to use (default: the paper's)."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON line."),
) -> None:
    """A* planning + smoothing time per task."""
    from ..recipe import load_recipe

    result = measure_expert(tasks=tasks, scenes=scenes, recipe=load_recipe(recipe) if recipe else None)
    _show(result, as_json, f"expert ({tasks} tasks)")


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
