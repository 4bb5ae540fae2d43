"""`collect-astar` end to end on the smoke recipe: layout, determinism, kill-and-resume, plain readers."""

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

WNM3D = [sys.executable, "-m", "wnm3d_cli.cli"]
TASKS = 40


def run(*args, check=True, **kw):
    proc = subprocess.run([*WNM3D, *map(str, args)], capture_output=True, text=True, **kw)
    if check and proc.returncode != 0:
        raise AssertionError(f"{args} failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return proc


def digests(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*.parquet"))
    }


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("astar") / "data"
    run("collect-astar", "--tasks", TASKS, "--out", out, "--recipe", "smoke", "--workers", "1")
    return out


def test_layout_and_metadata(dataset):
    for rel in ("meta/info.json", "meta/stats.json", "meta/manifest.json", "episodes/shard-00000.parquet",
                "frames/shard-00002.parquet"):
        assert (dataset / rel).exists(), rel
    info = json.loads((dataset / "meta/info.json").read_text())
    assert info["kind"] == "astar" and info["schema_version"] == 1 and info["tasks"] == TASKS
    assert info["counts"]["episodes"] == TASKS and info["counts"]["frames"] > TASKS
    assert info["image"]["height"] == 64 and info["image"]["width"] == 128
    stats = json.loads((dataset / "meta/stats.json").read_text())["action"]
    assert len(stats["q01"]) == 3 and all(a < b for a, b in zip(stats["q01"], stats["q99"]))


def test_other_worker_count_gives_identical_shards(dataset, tmp_path):
    out = tmp_path / "w2"
    run("collect-astar", "--tasks", TASKS, "--out", out, "--recipe", "smoke", "--workers", "2")
    assert digests(out) == digests(dataset)
    assert (out / "meta/stats.json").read_bytes() == (dataset / "meta/stats.json").read_bytes()


def test_killed_run_resumes_to_the_same_bytes(dataset, tmp_path):
    out = tmp_path / "killed"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([*WNM3D, "collect-astar", "--tasks", str(TASKS), "--out", str(out), "--recipe", "smoke"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / "episodes" / "shard-00000.parquet").exists():
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert not (out / "meta/info.json").exists()
    run("collect-astar", "--tasks", TASKS, "--out", out, "--recipe", "smoke")
    assert digests(out) == digests(dataset)
    again = run("collect-astar", "--tasks", TASKS, "--out", out, "--recipe", "smoke")
    assert "nothing to do" in again.stderr


def test_split_across_machines_gives_the_same_bytes(dataset, tmp_path):
    out = tmp_path / "split"
    first = run("collect-astar", "--tasks", TASKS, "--out", out, "--shard-index", 1, "--num-shards", 2)
    assert "waiting for the other shard sets" in first.stderr and not (out / "meta/info.json").exists()
    run("collect-astar", "--tasks", TASKS, "--out", out, "--shard-index", 0, "--num-shards", 2)
    assert digests(out) == digests(dataset)
    assert (out / "meta/info.json").read_bytes() == (dataset / "meta/info.json").read_bytes()


def test_plain_pyarrow_reads_every_shard_without_wnm3d(dataset):
    code = f"""
import sys, pathlib, pyarrow.parquet as pq
root = pathlib.Path({str(dataset)!r})
n = 0
for p in sorted(root.rglob('*.parquet')):
    t = pq.read_table(p)
    assert t.num_rows > 0
    n += 1
ep = pq.read_table(root / 'episodes').to_pylist()
fr = pq.read_table(root / 'frames', columns=['episode_index', 'frame_index', 'pose'])
assert len(ep) == {TASKS} and fr.num_rows == sum(e['num_frames'] for e in ep)
assert 'wnm3d_cli' not in sys.modules
print(n)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert int(proc.stdout) == 6


def test_loader_samples_match_the_stored_trajectory(dataset):
    from wnm3d_cli.data.loader import SampleSpec, TrajectorySamples
    from wnm3d_cli.data.reader import DatasetReader
    from wnm3d_cli.recipe import load_recipe

    recipe = load_recipe("smoke")
    reader = DatasetReader(dataset, recipe=recipe, kinds=("astar",))
    spec = SampleSpec(recipe.model.history, 32, reader.normalizer(4.0, 32))
    ds = TrajectorySamples(reader, spec, seed=0)
    sample = ds[3]
    k = recipe.model.history
    assert sample["history"].shape == (k, 64, 128, 3) and sample["future"].shape == (32, 64, 128, 3)
    t = sample["t"]
    frames = reader.rgb(sample["episode_index"], [0, t])
    assert np.array_equal(sample["history"][0].numpy(), frames[0])
    assert np.array_equal(sample["history"][-1].numpy(), frames[1])
    assert np.array_equal(sample["current"].numpy(), frames[1])
    ds.set_epoch(0)
    again = ds[3]
    assert again["t"] == t and np.array_equal(again["actions"].numpy(), sample["actions"].numpy())
    last = ds.sample_at(3, reader.episode(sample["episode_index"])["num_frames"] - 1)
    assert np.all(last["actions_raw"].numpy() == 0)


def test_inspect_summarises_and_draws(dataset, tmp_path):
    proc = run("inspect", dataset, "--json", "--contact-sheet", tmp_path / "sheet.png")
    summary = json.loads(proc.stdout)
    assert summary["episodes"] == TASKS and summary["kind"] == "astar"
    assert summary["bytes_per_frame"] > 0 and "frames" in summary["schemas"]
    assert (tmp_path / "sheet.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bad_input_is_one_line_exit_2(dataset, tmp_path):
    for args in (["collect-astar", "--tasks", 0, "--out", tmp_path / "z"],
                 ["collect-astar", "--tasks", -3, "--out", tmp_path / "z"],
                 ["collect-astar", "--tasks", TASKS + 1, "--out", dataset],
                 ["collect-astar", "--tasks", TASKS, "--out", dataset, "--recipe", "cpu"],
                 ["inspect", tmp_path / "missing"]):
        proc = run(*args, check=False)
        assert proc.returncode == 2, (args, proc.stderr)
        assert proc.stderr.strip().startswith("error:") and len(proc.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "z").exists()
    broken = tmp_path / "broken"
    subprocess.run(["cp", "-r", str(dataset), str(broken)], check=True)
    shard = broken / "frames" / "shard-00001.parquet"
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    before = digests(dataset)
    proc = run("inspect", broken, "--contact-sheet", tmp_path / "s.png", check=False)
    assert proc.returncode == 2 and "truncated or corrupt" in proc.stderr
    assert digests(dataset) == before
