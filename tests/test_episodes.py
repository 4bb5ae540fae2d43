"""Official splits (frozen, checksummed, reproducible) and the disjoint training-task sampler."""

from __future__ import annotations

import gzip
import hashlib
import math

import numpy as np
import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.recipe import ExpertConfig
from wnm3d_cli.sim import episodes as E
from wnm3d_cli.sim.scene import load_scene

# sha256 of the decompressed split files. A change here moves the benchmark: regenerate with
# `python -m wnm3d_cli.sim.episodes` only on purpose (and bump BENCHMARK_VERSION).
CHECKSUMS = {
    "seen": "48ed877dbb7189f92cff41aa37d3c2ffd2285ff2d98ee5724c97faaac35faf02",
    "unseen": "43f3997e430946a45e1f3679831015a3a1a1ad9a73d742b2113e690197d20363",
}


@pytest.mark.parametrize("split", ["seen", "unseen"])
def test_frozen_split_checksum(split):
    assert E.split_checksum(split) == CHECKSUMS[split]


@pytest.mark.parametrize("split", ["seen", "unseen"])
def test_regenerating_reproduces_the_stored_rows(split):
    stored = E.official_split(split)[:10]
    regenerated = E.regenerate_split(split, count=10)
    assert E.encode_split(regenerated) == E.encode_split(stored)


@pytest.mark.parametrize("split,scene_set,count", [("seen", "seen", 1000), ("unseen", "unseen", 5000)])
def test_split_shape(split, scene_set, count):
    eps = E.official_split(split)
    assert len(eps) == count
    assert [e.episode_id for e in eps] == [f"{split}-{i:05d}" for i in range(count)]
    assert all(e.split == split and e.scene_id.startswith(f"{scene_set}-") for e in eps)
    assert len({e.scene_id for e in eps}) == (120 if split == "seen" else 40)
    assert all(e.instruction and e.instruction.endswith(".") for e in eps)


@pytest.mark.parametrize("split", ["seen", "unseen"])
def test_lengths_spread_from_a_few_metres_to_fifteen(split):
    lengths = np.array([e.geodesic_m for e in E.official_split(split)])
    assert lengths.min() >= 4.0 and lengths.max() <= 15.0
    counts = [c for _, c in E.length_histogram(E.official_split(split))]
    assert len(counts) == 11 and min(counts) >= 0.04 * len(lengths)  # every metre of 4..15 well populated
    prefix = np.array([e.geodesic_m for e in E.official_split(split)[:20]])
    assert prefix.min() < 6.0 and prefix.max() > 13.0  # even a short prefix spans the range


@pytest.mark.parametrize("split", ["seen", "unseen"])
def test_starts_and_goals_are_free_and_consistent(split):
    for ep in E.official_split(split)[:12]:
        scene = load_scene(ep.scene_id)
        assert scene.is_free(*ep.start[:2]) and scene.is_free(*ep.goal)
        assert scene.room_at(*ep.goal) >= 0
        plan = ep.plan(ExpertConfig())
        assert math.isclose(plan.geodesic_m, ep.geodesic_m, abs_tol=1e-3)
        assert np.allclose(plan.points[0], ep.start[:2]) and np.allclose(plan.points[-1], ep.goal)


def test_unknown_split_is_a_user_error():
    with pytest.raises(UserError, match="unknown split"):
        E.official_split("train")
    with pytest.raises(UserError, match="unknown split"):
        E.split_checksum("val")


def test_split_file_bytes_are_deterministic(tmp_path):
    eps = E.official_split("seen")[:5]
    a, b = tmp_path / "a.jsonl.gz", tmp_path / "b.jsonl.gz"
    digest = E.write_split_file(a, eps)
    E.write_split_file(b, eps)
    assert a.read_bytes() == b.read_bytes()
    assert digest == hashlib.sha256(gzip.decompress(a.read_bytes())).hexdigest()
    rows = gzip.decompress(a.read_bytes()).decode().splitlines()
    assert [E.Episode.from_row(__import__("json").loads(r)) for r in rows] == eps


def test_target_lengths_sweep_the_range_evenly():
    t = np.array([E.target_length(i) for i in range(1000)])
    assert t.min() >= 4.0 and t.max() <= 15.0
    hist, _ = np.histogram(t, bins=11, range=(4.0, 15.0))
    assert hist.min() >= 85 and hist.max() <= 95


def test_coincidence_needs_the_same_scene_start_and_goal():
    a = E.Episode("train-0-000000", "train", "seen-0001", (1.0, 1.0, 0.0), (5.0, 5.0), 6.0, "x")
    near = E.Episode("seen-00001", "seen", "seen-0001", (1.5, 1.2, 2.0), (5.3, 4.6), 6.1, "y")
    assert E.coincides(a, near)
    assert not E.coincides(a, E.Episode("seen-00001", "seen", "seen-0002", near.start, near.goal, 6.1, "y"))
    assert not E.coincides(a, E.Episode("seen-00001", "seen", "seen-0001", (3.0, 1.0, 0.0), near.goal, 6.1, "y"))
    assert not E.coincides(a, E.Episode("seen-00001", "seen", "seen-0001", near.start, (5.0, 6.5), 6.1, "y"))


def test_training_tasks_are_deterministic_and_on_seen_scenes():
    tasks = E.training_tasks(6, seed=7)
    assert [t.episode_id for t in tasks] == [f"train-7-{i:06d}" for i in range(6)]
    assert tasks[3] == E.training_task(3, seed=7)
    assert all(t.scene_id.startswith("seen-") and 4.0 <= t.geodesic_m <= 15.0 for t in tasks)
    assert E.training_tasks(3, seed=8)[0] != tasks[0]


def test_training_tasks_never_coincide_with_seen_episodes():
    seen = E.official_split("seen")
    for task in E.training_tasks(16, seed=7):
        assert not any(E.coincides(task, ep) for ep in seen)


def test_a_coinciding_candidate_is_rejected(monkeypatch):
    first = E.training_task(0, seed=7)
    twin = E.Episode("seen-99999", "seen", first.scene_id, first.start, first.goal, first.geodesic_m, "twin")
    monkeypatch.setattr(E, "_seen_by_scene", lambda: {first.scene_id: (twin,)})
    redrawn = E.training_task(0, seed=7)
    assert redrawn.episode_id == first.episode_id and not E.coincides(redrawn, twin)


def test_negative_task_counts_are_user_errors():
    with pytest.raises(UserError):
        E.training_tasks(-1, seed=0)
    with pytest.raises(UserError):
        E.training_task(-3, seed=0)


def test_render_command_takes_an_episode(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "map.png"
    cmd = [sys.executable, "-m", "wnm3d_cli.cli", "render", "--episode", "seen/3", "--map", "--out", str(out)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    assert out.exists() and "seen-0003" in proc.stderr + proc.stdout
    bad = subprocess.run(cmd[:5] + ["seen/1000", "--out", str(tmp_path / "x.png")], capture_output=True, text=True)
    assert bad.returncode == 2 and "0..999" in bad.stderr and not (tmp_path / "x.png").exists()
