"""Checkpoints as LeRobot lays them out, written atomically: open, check, save, fingerprint.

```
RUN/step-000500/  model.safetensors  config.json  recipe.toml  action_stats.json
                  training_state/{optimizer.pt, state.json}
RUN/final/        the same, written once training finishes (what the next make target reads)
```
A checkpoint folder is assembled under a temporary name and renamed into place, so its existence
means it is complete; a run killed while saving leaves only a temporary that the next run removes.

Why in the base layer: training writes checkpoints, and the policy, the baselines, the frame cache
and the commands read them; none of those readers may depend on `train/`. Resuming a run (the
newest complete step checkpoint, pruning, the shared loop) is training's and lives in
:mod:`wnm3d_cli.train.loop`.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from . import __version__
from .errors import UserError
from .io import atomic_dir, canonical_json
from .recipe import Recipe, first_difference, recipe_from_dict

STEP_DIR = re.compile(r"^step-(\d{6,})$")
FINAL = "final"


@dataclass(frozen=True)
class Checkpoint:
    path: Path
    config: dict[str, Any]

    @property
    def step(self) -> int:
        return int(self.config["step"])

    @property
    def variant(self) -> str:
        return self.config["variant"]

    def recipe(self, what: str | None = None) -> Recipe:
        """The recipe the checkpoint was trained under; one that is not a valid recipe (an unknown
        or ill-typed key) is a one-line UserError naming ``what`` (the flag that gave the checkpoint;
        default its path). An unreadable file was refused by :func:`open_checkpoint` already."""
        import tomllib

        try:
            return recipe_from_dict(tomllib.loads((self.path / "recipe.toml").read_text()))
        except UserError as exc:
            raise UserError(f"{what or self.path}: its recipe.toml is invalid ({exc})") from None

    def config_digest(self) -> str:
        """The first 16 hex digits of ``config.json``'s sha256: what names the checkpoint in results."""
        return hashlib.sha256((self.path / "config.json").read_bytes()).hexdigest()[:16]

    def action_stats(self) -> dict[str, Any]:
        return json.loads((self.path / "action_stats.json").read_text())

    def state_dict(self) -> dict[str, torch.Tensor]:
        """The stored weights: THE reader of `model.safetensors`; any failure to read it is a UserError."""
        path = self.path / "model.safetensors"
        try:
            return load_file(path)
        except Exception as exc:  # SafetensorError (truncated, corrupt), OSError, MemoryError of a bad header
            raise UserError(f"checkpoint {self.path}: model.safetensors is truncated or corrupt "
                            f"({_first_line(exc)}); {_remedy(self.path)}") from None

    def load_into(self, module: torch.nn.Module, what: str, **kwargs: Any) -> None:
        """Load the stored weights into `module` (strict unless told otherwise); a missing, unexpected or
        misshapen tensor is a UserError naming the checkpoint."""
        state = self.state_dict()
        try:
            module.load_state_dict(state, **kwargs)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise UserError(f"{what} ({self.path}) does not fit this model ({_first_line(exc)}); "
                            f"it was saved by another model or edited") from None

    def training_state(self) -> dict[str, Any]:
        folder = self.path / "training_state"
        try:
            state = json.loads((folder / "state.json").read_text())
            state["optimizer"] = torch.load(folder / "optimizer.pt", map_location="cpu", weights_only=False)
        except Exception as exc:  # missing, truncated (EOFError, UnpicklingError, RuntimeError) or not JSON
            raise UserError(f"checkpoint {self.path}: training_state/ is unreadable ({_first_line(exc)}); "
                            f"{_remedy(self.path)}") from None
        return state


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}" if text else type(exc).__name__


def _remedy(path: Path) -> str:
    if STEP_DIR.match(path.name):
        return f"delete {path} to resume from the checkpoint before it"
    return "restore it from a copy or train it again"


def relative_location(path: str | Path, run: str | Path) -> str:
    """Where an input is, as stored in a run folder: relative to that folder, so the record stays
    true when the run folder is moved or copied with its inputs. Identity never rests on it."""
    import os

    return os.path.relpath(Path(path).absolute(), Path(run).absolute())


def checkpoint_fingerprint(ckpt: "Checkpoint | str | Path") -> str:
    """A checkpoint's content identity: one digest of its config.json, recipe.toml, action_stats.json
    and model.safetensors (read in blocks; seconds per GB). It holds no path, so a moved or copied
    checkpoint keeps it, and the same config with other weights or statistics does not."""
    import hashlib

    path = ckpt.path if isinstance(ckpt, Checkpoint) else open_checkpoint(ckpt).path
    digest = hashlib.sha256()
    for name in ("config.json", "recipe.toml", "action_stats.json", "model.safetensors"):
        digest.update(name.encode() + b"\0")
        try:
            with open(path / name, "rb") as fh:
                while block := fh.read(1 << 24):
                    digest.update(block)
        except OSError as exc:
            raise UserError(f"checkpoint {path}: {name} is unreadable ({_first_line(exc)})") from None
    return digest.hexdigest()[:16]


def save_checkpoint(
    path: Path,
    *,
    model_state: dict[str, torch.Tensor],
    recipe: Recipe,
    action_stats: dict[str, Any],
    step: int,
    config: dict[str, Any],
    optimizer_state: dict[str, Any] | None = None,
    training_state: dict[str, Any] | None = None,
) -> Path:
    """Write one complete checkpoint folder at `path` (replacing nothing: `path` must not exist)."""
    if path.exists():
        raise FileExistsError(path)
    with atomic_dir(path) as tmp:
        save_file({k: v.detach().contiguous().cpu() for k, v in model_state.items()}, tmp / "model.safetensors")
        full_config = {
            "step": step,
            "variant": recipe.model.variant,
            "recipe_name": recipe.name,
            "recipe_hash": recipe.hash,
            "codebase_version": __version__,
            **config,
        }
        (tmp / "config.json").write_text(canonical_json(full_config))
        (tmp / "recipe.toml").write_text(recipe.to_toml())
        (tmp / "action_stats.json").write_text(canonical_json(action_stats))
        if optimizer_state is not None or training_state is not None:
            (tmp / "training_state").mkdir()
            torch.save(optimizer_state or {}, tmp / "training_state" / "optimizer.pt")
            (tmp / "training_state" / "state.json").write_text(canonical_json(training_state or {}))
    return path


def open_checkpoint(path: str | Path) -> Checkpoint:
    path = Path(path)
    if path.is_dir() and not (path / "config.json").exists() and (path / FINAL / "config.json").exists():
        path = path / FINAL
    config_path = path / "config.json"
    if not config_path.exists():
        raise UserError(f"no checkpoint at {path} (config.json missing)")
    try:
        config = json.loads(config_path.read_text())
    except json.JSONDecodeError:
        raise UserError(f"{config_path} is not valid JSON") from None
    if not isinstance(config, dict):
        raise UserError(f"{config_path} is not a checkpoint config (a JSON object expected)")
    for name in ("model.safetensors", "recipe.toml", "action_stats.json"):
        if not (path / name).is_file():
            raise UserError(f"checkpoint {path} is incomplete ({name} missing)")
    ckpt = Checkpoint(path, config)
    _check_consistent(ckpt)
    return ckpt


def _check_consistent(ckpt: Checkpoint) -> None:
    """config.json and recipe.toml must describe one model: an edited or mixed checkpoint is refused
    before anything trusts one of them (the variant picks the network, the recipe its sizes)."""
    import tomllib

    try:
        table = tomllib.loads((ckpt.path / "recipe.toml").read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise UserError(f"checkpoint {ckpt.path}: recipe.toml is unreadable ({_first_line(exc)})") from None
    model = table.get("model") if isinstance(table.get("model"), dict) else {}
    for key, stored in (("variant", model.get("variant", "3d")), ("recipe_name", table.get("name", "paper"))):
        if key in ckpt.config and ckpt.config[key] != stored:
            raise UserError(f"checkpoint {ckpt.path} contradicts itself: config.json says {key} "
                            f"{ckpt.config[key]!r}, recipe.toml {stored!r}; restore it from a copy or train it again")


def model_view(recipe: Recipe) -> dict:
    """What a checkpoint's weights depend on: another value here means another model. The benchmark
    level is not among them: a policy trained on one level runs (and fine-tunes) on the other."""
    sim = asdict(recipe.sim)
    sim.pop("level")
    return {"model": asdict(recipe.model), "sim": sim}


def check_compatible(ckpt_recipe: Recipe, recipe: Recipe, what: str) -> None:
    if ckpt_recipe.model.variant != recipe.model.variant:
        raise UserError(f"{what} is a WNM-{ckpt_recipe.model.variant.upper()} checkpoint, "
                        f"this run is WNM-{recipe.model.variant.upper()} (--variant)")
    if model_view(ckpt_recipe) != model_view(recipe):
        diff = first_difference(model_view(ckpt_recipe), model_view(recipe))
        raise UserError(f"{what} was trained under another recipe ({diff})")
