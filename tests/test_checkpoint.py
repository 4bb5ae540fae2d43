"""Checkpoint folders: atomic, complete, newest-complete resumption, stale temporaries removed."""

import json

import torch
import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.recipe import load_recipe
from wnm3d_cli.checkpoint import FINAL, open_checkpoint, save_checkpoint
from wnm3d_cli.train.loop import latest_checkpoint, prune, run_steps, step_path
from wnm3d_cli.train.distributed import Distributed

RECIPE = load_recipe("smoke")
STATS = {"q01": [0.0, -1.0, -0.5], "q99": [1.0, 1.0, 0.5], "scale": 4.0, "width": 32}


def _save(run, step, value=1.0):
    return save_checkpoint(
        step_path(run, step),
        model_state={"w": torch.full((2, 2), value)},
        recipe=RECIPE,
        action_stats=STATS,
        step=step,
        config={"stage": 1},
        optimizer_state={"state": {}, "param_groups": [{"lr": 0.1}]},
        training_state={"epoch": 2, "position": 5},
    )


def test_round_trip(tmp_path):
    _save(tmp_path, 10, 3.0)
    ckpt = open_checkpoint(step_path(tmp_path, 10))
    assert ckpt.step == 10 and ckpt.variant == "3d" and ckpt.config["recipe_hash"] == RECIPE.hash
    assert torch.equal(ckpt.state_dict()["w"], torch.full((2, 2), 3.0))
    assert ckpt.recipe() == RECIPE and ckpt.action_stats() == STATS
    state = ckpt.training_state()
    assert state["epoch"] == 2 and state["optimizer"]["param_groups"][0]["lr"] == 0.1


def test_a_broken_recipe_is_one_line_naming_the_flag_and_the_digest_names_the_config(tmp_path):
    path = _save(tmp_path, 10)
    digest = open_checkpoint(path).config_digest()
    assert len(digest) == 16 and digest == open_checkpoint(_save(tmp_path / "again", 10)).config_digest()
    assert open_checkpoint(_save(tmp_path / "other", 11)).config_digest() != digest  # another step's config
    (path / "recipe.toml").write_text("[model\n")
    with pytest.raises(UserError, match=r"recipe.toml is unreadable \(") as caught:
        open_checkpoint(path)
    assert "\n" not in str(caught.value)
    (path / "recipe.toml").write_text('name = "smoke"\n[model]\nwidht = 3\n')
    with pytest.raises(UserError, match=r"^--init x: its recipe.toml is invalid \(.*widht") as caught:
        open_checkpoint(path).recipe("--init x")
    assert "\n" not in str(caught.value)
    with pytest.raises(UserError, match=f"^{path}: its recipe.toml is invalid"):
        open_checkpoint(path).recipe()


def test_newest_complete_checkpoint_wins_and_temporaries_go(tmp_path):
    _save(tmp_path, 5)
    _save(tmp_path, 20)
    stale = tmp_path / ".tmp-step-000030.abc"
    stale.mkdir()
    (stale / "model.safetensors").write_bytes(b"half")
    assert latest_checkpoint(tmp_path).step == 20
    assert not stale.exists()
    assert latest_checkpoint(tmp_path / "nothing") is None


def test_existing_checkpoint_is_never_overwritten(tmp_path):
    _save(tmp_path, 5, 1.0)
    with pytest.raises(FileExistsError):
        _save(tmp_path, 5, 2.0)
    assert torch.equal(open_checkpoint(step_path(tmp_path, 5)).state_dict()["w"], torch.ones(2, 2))


def test_incomplete_or_missing_checkpoint_is_a_user_error(tmp_path):
    with pytest.raises(UserError, match="no checkpoint"):
        open_checkpoint(tmp_path / "missing")
    path = _save(tmp_path, 1)
    (path / "action_stats.json").unlink()
    with pytest.raises(UserError, match="incomplete"):
        open_checkpoint(path)


def test_prune_keeps_the_newest(tmp_path):
    for s in (1, 2, 3, 4):
        _save(tmp_path, s)
    prune(tmp_path, keep=2)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step-000003", "step-000004"]


def test_the_shared_training_loop_checkpoints_and_resumes_without_repeating_a_log_line(tmp_path):
    saved, seen = [], []

    def save(path, step):
        path.mkdir()
        saved.append((path.name, step))

    def loop(start, limit=None):
        return run_steps(tmp_path, start, 5, limit=limit, dist=Distributed.single(), every=2, keep=1,
                         step=lambda i: {"update": i + 1}, save=save, on_record=seen.append, key="update")

    loop(0, limit=3)  # killed after update 3: its line is logged, its checkpoint (at 2) is older
    assert saved == [("step-000002", 2)]
    assert [r["update"] for r in seen] == [1, 2, 3]
    assert loop(2) == tmp_path / FINAL  # resumed from the checkpoint at 2
    assert saved[1:] == [("step-000004", 4), (FINAL, 5)]
    lines = [json.loads(line)["update"] for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert lines == [1, 2, 3, 4, 5]
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == [FINAL, "step-000004"]  # pruned to keep=1
    before = (len(seen), len(saved))
    assert loop(-1) == tmp_path / FINAL and (len(seen), len(saved)) == before  # a finished run does nothing
