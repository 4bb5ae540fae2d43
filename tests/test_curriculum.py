"""The smoke curriculum end to end through `make`: the whole ablation and its report, a rerun that
does nothing, and a chain killed in the middle of Stage II that resumes to the same report.

The interrupted chain starts from a copy of the clean run without the 3d Stage-II checkpoint and
everything downstream of it (its evaluations, the Stage-III records and ridge, Stage III and its
evaluations, the report): those are exactly the files the kill affects, so the rerun has to rebuild
them from a half-trained Stage II, and the report has to come out byte for byte as the clean one.
Copying the rest keeps the test at about a third of a second full chain.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest
from cli_helpers import run as wnm3d

ROOT = Path(__file__).resolve().parents[1]
VARIANTS, CONFIGS, SPLITS = ("3d", "2d"), ("stage1", "stage2", "stage1grpo", "stage3"), ("seen", "unseen")
AGENTS = ("random", "forward", "oracle", "bc")  # bc: the behaviour-cloning baseline, trained by the chain
# what a kill during 3d Stage II invalidates (relative to runs/smoke/)
DOWNSTREAM = ("ckpt/3d/stage2", "ckpt/3d/stage3", "data/3d/records2", "data/3d/records2.ridge.json",
              "results/3d/stage2", "results/3d/stage3", "results/REPORT.md", "results/summary.json", "results/figures")
CHAIN_TIMEOUT = 1500


def make(runs: Path, *targets: str, check: bool = True, **popen) -> subprocess.CompletedProcess:
    proc = subprocess.run(["make", "-C", str(ROOT), "RECIPE=smoke", f"RUNS={runs}", *targets], capture_output=True,
                          text=True, timeout=CHAIN_TIMEOUT)
    if check:
        assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-4000:]
    return proc


def ablation_files(run: Path) -> list[Path]:
    files = [run / "results" / v / c / s / "metrics.json" for v in VARIANTS for c in CONFIGS for s in SPLITS]
    return files + [run / "results" / "baselines" / a / s / "metrics.json" for a in AGENTS for s in SPLITS]


def report_bytes(run: Path) -> dict[str, bytes]:
    results = run / "results"
    paths = [results / "REPORT.md", results / "summary.json", *sorted((results / "figures").glob("*.png"))]
    return {str(p.relative_to(run)): p.read_bytes() for p in paths}


def tensors(folder: Path) -> dict:
    from safetensors.torch import load_file

    return load_file(str(folder / "model.safetensors"))


@pytest.fixture(scope="module")
def clean(tmp_path_factory) -> Path:
    runs = tmp_path_factory.mktemp("clean")
    make(runs, "curriculum")
    return runs / "smoke"


def test_the_dry_run_wires_the_eight_configurations(tmp_path):
    text = " ".join(make(tmp_path, "-n", "ablation").stdout.replace("\\\n", " ").split())
    data, ckpt = f"{tmp_path}/smoke/data", f"{tmp_path}/smoke/ckpt"
    for v in VARIANTS:  # the full curriculum: Stage-II records; the ablation: the Stage-I collection
        assert f"dagger-collect --recipe smoke --variant {v} --policy {ckpt}/{v}/stage2 --out {data}/{v}/records2" in text
        assert (f"--init {ckpt}/{v}/stage2 --data {data}/{v}/records2 --flow-ridge {data}/{v}/records2.ridge.json "
                f"--out {ckpt}/{v}/stage3") in text
        assert (f"--init {ckpt}/{v}/stage1 --data {data}/{v}/dagger1 --flow-ridge {data}/{v}/dagger1.ridge.json "
                f"--out {ckpt}/{v}/stage1grpo") in text
    assert text.count("wnm3d grpo ") == 4 and text.count("wnm3d fit-flow-ridge ") == 4
    assert text.count("wnm3d evaluate ") == 16 + 8 and text.count("--seed 1140") == 24
    assert f"bc-train --recipe smoke --data {data}/astar --out {ckpt}/bc" in text
    assert f"evaluate --recipe smoke --policy {ckpt}/bc --split unseen --seed 1140" in text
    help_text = "\n" + make(tmp_path, "help").stdout
    for target in ("setup", "test", "stage1", "stage2", "stage3", "eval", "ablation", "report", "curriculum", "help"):
        assert f"\n{target} " in help_text, target


def test_under_torchrun_only_the_rank_aware_steps_are_launched_with_it(tmp_path):
    """LAUNCH=torchrun starts every step that splits its work over ranks; encoder pretraining and
    the ridge fit have no ranks, and several copies of them would race on one output folder."""
    launch = "LAUNCH=torchrun --nproc_per_node 2 -m wnm3d_cli.cli"
    lines = make(tmp_path, "-n", "ablation", launch).stdout.replace("\\\n", " ").splitlines()
    rankless = ("pretrain-vae", "pretrain-geo", "fit-flow-ridge", "bc-train")
    for command in ("collect-astar", "sft", "dagger-collect", "grpo", "evaluate", *rankless):
        steps = [line for line in lines if f" {command} " in line]
        launched = {line.split()[1] == "torchrun" for line in steps}  # OMP_NUM_THREADS=1 <launcher> ...
        assert steps and launched == {command not in rankless}, command


@pytest.mark.parametrize("command", ["pretrain-vae", "pretrain-geo", "fit-flow-ridge", "bc-train"])
def test_a_rankless_command_under_several_ranks_is_refused(tmp_path, command):
    env = {**os.environ, "WORLD_SIZE": "2", "RANK": "1"}
    proc = wnm3d(command, "--data", tmp_path / "data", "--out", tmp_path / "out", "--recipe", "smoke", check=False, env=env)
    assert proc.returncode == 2 and "runs as one process, but WORLD_SIZE is 2" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and not (tmp_path / "out").exists()


def test_the_chain_builds_the_whole_ablation_and_its_report(clean):
    missing = [str(p) for p in ablation_files(clean) if not p.exists()]
    assert not missing
    summary = json.loads((clean / "results" / "summary.json").read_text())
    assert summary["missing"] == [] and summary["recipe"] == "smoke" and summary["seed"] == 1140
    for v in VARIANTS:
        for c in CONFIGS:
            assert summary["training"][v][c]["finished"], (v, c)
    names = sorted(p.name for p in (clean / "results" / "figures").glob("*.png"))
    assert names == ["grpo_diagnostics.png", "sr_spl_by_stage.png", "training_curves.png", "trajectories.png"]
    text = (clean / "results" / "REPORT.md").read_text()
    assert "Not run yet" not in text and "## Table 1" in text and "## Table 2" in text
    # `report` probed every checkpoint (smoke: one demonstration a split, its last frame among the states)
    probes = summary["probes"]
    assert all(probes[v][c][s]["end_states"] == 1 for v in VARIANTS for c in CONFIGS for s in SPLITS)
    assert probes["baselines"]["bc"]["seen"]["end_states"] == 1 and "## Learnability probe" in text
    assert summary["training"]["3d"]["stage1"]["stop_labels"]["samples"] == 32  # 16 tasks x 2 epochs


def test_a_finished_chain_is_left_alone(clean):
    before = {p: p.stat().st_mtime_ns for p in clean.rglob("*") if p.is_file()}
    proc = make(clean.parent, "curriculum")
    assert "nothing to do" in proc.stdout
    assert {p: p.stat().st_mtime_ns for p in clean.rglob("*") if p.is_file()} == before
    assert make(clean.parent, "-q", "ablation", check=False).returncode == 0
    assert make(clean.parent, "-q", "report", check=False).returncode == 0


def test_a_chain_killed_in_stage_two_resumes_to_the_same_report(clean, tmp_path):
    run = tmp_path / "smoke"
    shutil.copytree(clean, run, symlinks=True,
                    ignore=lambda folder, names: [n for n in names
                                                  if str((Path(folder) / n).relative_to(clean)) in DOWNSTREAM])
    proc = subprocess.Popen(["make", "-C", str(ROOT), "RECIPE=smoke", f"RUNS={tmp_path}", "curriculum"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    stage2 = run / "ckpt" / "3d" / "stage2"
    deadline = time.monotonic() + CHAIN_TIMEOUT
    try:
        while not any(stage2.glob("step-*")):  # a checkpoint is on disk: training is under way
            assert proc.poll() is None, "the chain ended before Stage II wrote a checkpoint"
            assert time.monotonic() < deadline
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # make and every step it started, at once
        proc.wait()
    assert not (stage2 / "final" / "config.json").exists(), "Stage II finished before the kill"
    assert not (run / "results" / "REPORT.md").exists()

    make(tmp_path, "curriculum")
    assert report_bytes(run) == report_bytes(clean)
    resumed, straight = tensors(stage2 / "final"), tensors(clean / "ckpt" / "3d" / "stage2" / "final")
    assert resumed.keys() == straight.keys()
    assert all(bool((resumed[k] == straight[k]).all()) for k in straight)
