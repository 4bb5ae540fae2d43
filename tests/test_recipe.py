"""Typed recipes: the bundled ones parse, unknown and ill-typed keys are named, the hash is stable."""

import subprocess
import sys

import pytest

from wnm3d_cli.errors import UserError
from wnm3d_cli.recipe import Recipe, load_recipe, recipe_from_dict


@pytest.mark.parametrize("name", ["smoke", "cpu", "paper"])
def test_bundled_recipes_parse_and_round_trip(name, tmp_path):
    recipe = load_recipe(name)
    assert recipe.name == name
    path = tmp_path / "resolved.toml"
    path.write_text(recipe.to_toml())
    again = load_recipe(path)
    assert again == recipe and again.hash == recipe.hash


def test_defaults_are_the_papers():
    r = Recipe()
    assert (r.model.history, r.model.blocks, r.model.actions_per_block, r.model.action_width) == (33, 4, 8, 32)
    assert r.flow.shift == 5.0 and r.flow.sample_steps == 16 and r.eval.stop_translation_m == 0.15
    assert r.sft.betas == (0.95, 0.999) and r.grpo.clip_visual == 5e-4 and r.grpo.eta_action == 0.20


def test_unknown_key_is_named():
    with pytest.raises(UserError, match=r"unknown recipe key 'model\.dit\.widht'"):
        recipe_from_dict({"model": {"dit": {"widht": 3}}})
    with pytest.raises(UserError, match="unknown recipe key 'colour'"):
        recipe_from_dict({"colour": 1})


@pytest.mark.parametrize(
    "table, message",
    [
        ({"sim": {"height": "tall"}}, "'sim.height' must be an integer"),
        ({"sim": {"hfov_deg": True}}, "'sim.hfov_deg' must be a number"),
        ({"model": {"variant": "4d"}}, "'model.variant' must be one of"),
        ({"model": {"adapter": {"lattice": [1, 2]}}}, "'model.adapter.lattice' must have 3 elements"),
        ({"sim": 3}, "'sim' must be a table"),
        ({"model": {"history": 32}}, "model.history must be 1 \\+ a multiple"),
        # K = 9 at the paper's frame size: the 2-D prefix is 3x5x10 tokens, the lattice must be too
        ({"model": {"history": 9}}, r"model.adapter.lattice must equal the WNM-2D history token grid \[3, 5, 10\]"),
    ],
)
def test_ill_typed_values_are_named(table, message):
    with pytest.raises(UserError, match=message):
        recipe_from_dict(table)


def test_hash_is_stable_across_processes_and_sensitive_to_values():
    code = "from wnm3d_cli.recipe import load_recipe; print(load_recipe('smoke').hash)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.strip()
    assert out == load_recipe("smoke").hash
    changed = recipe_from_dict({"name": "smoke", "sft": {"lr": 0.5}})
    assert changed.hash != recipe_from_dict({"name": "smoke"}).hash


def test_variant_override_and_bad_variant():
    assert load_recipe("paper", "2d").model.variant == "2d"
    with pytest.raises(UserError, match="--variant"):
        load_recipe("paper", "5d")


def test_malformed_and_missing_files(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed")
    with pytest.raises(UserError, match="not valid TOML"):
        load_recipe(bad)
    with pytest.raises(UserError, match="recipe file not found"):
        load_recipe(tmp_path / "nope.toml")


def test_the_paper_keeps_its_values_where_the_embedded_recipes_deviate():
    """Issue 22: STOP-aware samples, the balanced action loss and video-only guidance in cpu/smoke."""
    from wnm3d_cli.recipe import recipe_from_dict

    paper = load_recipe("paper")
    assert paper.flow.action_loss_reduction == "all" and paper.flow.action_loss_weight == 1.0
    assert not paper.flow.guide_actions and paper.sft.stop_region_m == 0.0 and paper.sft.stop_fraction == 0.0
    for name in ("cpu", "smoke"):
        r = load_recipe(name)
        assert r.flow.action_loss_reduction == "valid" and r.flow.action_loss_weight == 1.0, name
        assert not r.flow.guide_actions and (r.sft.stop_region_m, r.sft.stop_fraction) == (2.0, 0.1), name
    cpu = load_recipe("cpu")
    assert cpu.eval.seen_episodes == cpu.eval.unseen_episodes == 100
    for table, key in (({"sft": {"stop_fraction": 1.0}}, "sft.stop_fraction"),
                       ({"sft": {"stop_region_m": 7.0}}, "sft.stop_region_m"),  # 28 actions of 0.25 m
                       ({"sft": {"stop_region_m": -1.0}}, "sft.stop_region_m"),
                       ({"eval": {"probe_episodes": -1}}, "eval.probe_episodes"),
                       ({"flow": {"action_loss_reduction": "sum"}}, "flow.action_loss_reduction")):
        with pytest.raises(UserError, match=key.replace(".", r"\.")):
            recipe_from_dict(table)
    assert recipe_from_dict({"sft": {"stop_region_m": 6.9, "stop_fraction": 0.5}}).sft.stop_fraction == 0.5
