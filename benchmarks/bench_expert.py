"""Expert planning speed on the `homes` benchmark: A* + shortcut + smoothing + resampling per task,
and the geodesic field per goal. Prints medians; the target is <= 30 ms per plan.

    .venv/bin/python benchmarks/bench_expert.py [--tasks 200] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from wnm3d_cli.expert import Unreachable, geodesic_field, plan_expert
from wnm3d_cli.expert import geodesic as geodesic_module
from wnm3d_cli.recipe import ExpertConfig
from wnm3d_cli.sim.scene import AGENT_DILATION_PX, load_scene, scene_ids


def sample_tasks(count: int, seed: int):
    """Random start/goal pairs on free floor of seen scenes, at least 2 m apart."""
    rng = np.random.default_rng(seed)
    ids = scene_ids("seen")
    tasks = []
    while len(tasks) < count:
        scene = load_scene(ids[int(rng.integers(len(ids)))])
        free = np.argwhere(~scene.dilated_occupancy(AGENT_DILATION_PX))
        a, b = (free[rng.integers(len(free), size=2)][:, ::-1] + 0.5) * scene.resolution
        if np.hypot(*(a - b)) >= 2.0:
            tasks.append((scene, a, b, float(rng.uniform(-np.pi, np.pi))))
    return tasks


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tasks", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    cfg = ExpertConfig()
    tasks = sample_tasks(args.tasks, args.seed)
    warm = tasks[0]
    plan_expert(warm[0], warm[1], warm[2], cfg, start_yaw=warm[3])  # compile / load numba caches

    field_ms, plan_ms, cold_ms, ratios, fallbacks, unreachable = [], [], [], [], 0, 0
    for scene, a, b, yaw in tasks:
        geodesic_module._CACHE.clear()
        t0 = time.perf_counter()
        field = geodesic_field(scene, b, AGENT_DILATION_PX)
        t1 = time.perf_counter()
        try:
            plan = plan_expert(scene, a, b, cfg, start_yaw=yaw)  # field cached: planning + smoothing only
        except Unreachable:
            unreachable += 1
            continue
        t2 = time.perf_counter()
        geodesic_module._CACHE.clear()
        t3 = time.perf_counter()
        plan_expert(scene, a, b, cfg, start_yaw=yaw)  # cold: field included
        t4 = time.perf_counter()
        field_ms.append(1e3 * (t1 - t0))
        plan_ms.append(1e3 * (t2 - t1))
        cold_ms.append(1e3 * (t4 - t3))
        ratios.append(plan.length_m / max(field.distance(a), 1e-9))
        fallbacks += plan.dilation_px != cfg.plan_dilation_px

    def stats(xs):
        xs = np.asarray(xs)
        return f"median {np.median(xs):6.2f}  p90 {np.percentile(xs, 90):6.2f}  max {xs.max():6.2f}"

    print(f"tasks {len(plan_ms)} planned, {unreachable} unreachable, {fallbacks} planned on the execution map")
    print(f"plan (A* + shortcut + smoothing + resampling) ms : {stats(plan_ms)}")
    print(f"geodesic field per goal ms                       : {stats(field_ms)}")
    print(f"plan with a cold field ms                        : {stats(cold_ms)}")
    print(f"expert length / geodesic distance                : {stats(ratios)}")


if __name__ == "__main__":
    main()
