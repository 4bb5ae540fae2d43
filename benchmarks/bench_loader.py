"""Loader throughput against training consumption on the `cpu` recipe (issue #3 target: >= 5x).

Collects a small `cpu`-recipe A* dataset if none is given, then times in one run:
  - the training-sample loader (K = 33 histories, 32-step futures, decoded frames) in samples/s,
  - one Stage-I training step of the cpu-recipe model (3d variant) in samples/s,
and prints one JSON line with both and their ratio. Usage:
    python benchmarks/bench_loader.py [DATASET_DIR] [--repeats 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import default_collate

from wnm3d_cli.data.loader import SampleSpec, TrajectorySamples
from wnm3d_cli.data.reader import DatasetReader
from wnm3d_cli.models.world_model import build_model
from wnm3d_cli.recipe import history_token_grid, load_recipe, validate
from wnm3d_cli.train.objective import world_action_objective


def with_history(recipe, k: int):
    """The recipe at K = k history frames, with the adapter lattice that K implies (validated)."""
    at_k = dataclasses.replace(recipe, model=dataclasses.replace(recipe.model, history=k))
    adapter = dataclasses.replace(at_k.model.adapter, lattice=history_token_grid(at_k))
    at_k = dataclasses.replace(at_k, model=dataclasses.replace(at_k.model, adapter=adapter))
    validate(at_k)
    return at_k


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("data", nargs="?")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--samples", type=int, default=64)
    parser.add_argument("--history", type=int, default=33, help="K (issue 3 asks for 33; the cpu recipe trains with 9)")
    args = parser.parse_args()
    recipe = with_history(load_recipe("cpu"), args.history)
    data = Path(args.data) if args.data else Path(tempfile.mkdtemp()) / "astar"
    if not (data / "meta" / "info.json").exists():
        subprocess.run([sys.executable, "-m", "wnm3d_cli.cli", "collect-astar", "--tasks", "64", "--out", str(data),
                        "--recipe", "cpu", "--workers", "2"], check=True)
    reader = DatasetReader(data, recipe)
    m = recipe.model
    ds = TrajectorySamples(reader, SampleSpec(m.history, m.blocks * m.actions_per_block,
                                              reader.normalizer(m.action_scale, m.action_width)), seed=0)
    n = min(args.samples, len(ds))
    ds[0]  # warm the shard caches
    loader_rates = []
    for r in range(args.repeats):
        ds.set_epoch(r + 1)
        tic = time.perf_counter()
        for i in range(n):
            ds[i]
        loader_rates.append(n / (time.perf_counter() - tic))

    model = build_model(recipe, seed=0).train()
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=1e-4)
    batch_size = recipe.sft.batch_size
    batch = default_collate([ds[i % len(ds)] for i in range(batch_size)])
    train_rates = []
    for r in range(args.repeats + 1):
        tic = time.perf_counter()
        loss, _ = world_action_objective(model, batch, seed=0, step=r, sample_ids=list(range(batch_size)))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if r:  # the first step warms up allocators and kernels
            train_rates.append(batch_size / (time.perf_counter() - tic))
    loader, train = float(np.median(loader_rates)), float(np.median(train_rates))
    print(json.dumps({"loader_samples_per_s": round(loader, 2), "train_samples_per_s": round(train, 2),
                      "ratio": round(loader / train, 2), "history": m.history, "batch": batch_size,
                      "threads": torch.get_num_threads(), "repeats": args.repeats}))


if __name__ == "__main__":
    main()
