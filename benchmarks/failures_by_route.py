"""Where a closed-loop evaluation fails, by the kind of route: an `evaluate` results folder, split up.

SR and OS say how often an agent succeeds; this says on which routes and how it fails. Every
episode of ``RESULTS/{split}/episodes.jsonl`` is put in one group by the doors its expert route
crosses (rooms changed along the A* samples; on the `easy` level 0 or 1), and within it by whether
the agent's first 1.5 m of travel heads within 45 degrees of the expert's first 1.5 m. Failures are
then told apart by how they ended: a STOP that never came within the success radius, a STOP after
having been within it, or running out of replans.

    .venv/bin/python benchmarks/failures_by_route.py RESULTS [--split seen] [--recipe cpu] [--json]

It replans the expert route of each episode (the same plan the metrics used), about 20 ms an episode.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from pathlib import Path

import numpy as np

from wnm3d_cli.recipe import load_recipe
from wnm3d_cli.tasks.benchmark import open_benchmark

HEADING_M = 1.5  # how far along both paths the first heading is read
HEADING_DEG = 45.0


def point_along(xy: np.ndarray, distance: float) -> np.ndarray:
    """The first sample at least `distance` metres along a polyline (its end if shorter)."""
    run = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    return xy[min(int(np.searchsorted(run, distance)), len(xy) - 1)]


def heading_error_deg(agent_xy: np.ndarray, expert_xy: np.ndarray) -> float:
    """Angle between the agent's and the expert's first HEADING_M of travel; inf if the agent barely moved."""
    a = point_along(agent_xy, HEADING_M) - agent_xy[0]
    b = point_along(expert_xy, HEADING_M) - expert_xy[0]
    if np.hypot(*a) < 0.3:
        return math.inf
    return abs(math.degrees(math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))))


def ending(row: dict) -> str:
    if row["SR"]:
        return "success"
    if row["stop_reason"] == "max_replans":
        return "ran out of replans"
    return "stopped, was within 3 m" if row["OS"] else "stopped, never within 3 m"


def analyse(results: Path, split: str, recipe_name: str) -> dict:
    recipe = load_recipe(recipe_name)
    bench = open_benchmark(recipe)
    episodes = {e.episode_id: e for e in bench.episodes(split)}
    rows = [json.loads(line) for line in (results / split / "episodes.jsonl").read_text().splitlines()]
    groups: dict[str, list[tuple[dict, float]]] = {}
    for row in rows:
        episode = episodes[row["episode_id"]]
        scene = bench.scene(episode.scene_id)
        expert = np.asarray(bench.plan(episode, recipe.expert).points)
        rooms = scene.rooms_at(expert)
        doors = int((np.diff(rooms[rooms >= 0]) != 0).sum())
        error = heading_error_deg(np.asarray(row["trajectory"])[:, :2], expert)
        groups.setdefault(f"{doors} door{'s' if doors != 1 else ''}", []).append((row, error))
    out = {}
    for name, members in sorted(groups.items()):
        entry = {"episodes": len(members), "SR": float(np.mean([r["SR"] for r, _ in members])),
                 "OS": float(np.mean([r["OS"] for r, _ in members]))}
        for label, keep in (("heads right", lambda e: e < HEADING_DEG), ("heads wrong", lambda e: e >= HEADING_DEG)):
            part = [r for r, e in members if keep(e)]
            entry[label] = {"episodes": len(part), "SR": float(np.mean([r["SR"] for r in part])) if part else None,
                            "endings": dict(Counter(ending(r) for r in part))}
        out[name] = entry
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="an `evaluate --out` folder's parent (holding SPLIT/episodes.jsonl)")
    parser.add_argument("--split", default="seen")
    parser.add_argument("--recipe", default="cpu")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    out = analyse(args.results, args.split, args.recipe)
    if args.json:
        print(json.dumps(out, indent=2))
        return
    for name, entry in out.items():
        print(f"{name}: {entry['episodes']} episodes, SR {entry['SR']:.3f}, OS {entry['OS']:.3f}")
        for label in ("heads right", "heads wrong"):
            part = entry[label]
            sr = "-" if part["SR"] is None else f"{part['SR']:.3f}"
            endings = ", ".join(f"{k} {v}" for k, v in sorted(part["endings"].items()))
            print(f"  {label} (first {HEADING_M} m within {HEADING_DEG:.0f} deg: {part['episodes']}): SR {sr}; {endings}")


if __name__ == "__main__":
    main()
