"""Stage I / II supervised world-action training (paper Appendix A.4), resumable to the bit.

The data order of every epoch is a permutation drawn from (seed, epoch) and each sample's flow
noise from (seed, step, sample), so the step alone says what comes next: resuming from the newest
complete checkpoint replays exactly the batches an uninterrupted run would have seen.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch.utils.data import ConcatDataset, default_collate

from ..checkpoint import check_compatible, checkpoint_fingerprint, open_checkpoint, relative_location
from ..data.chunks import ChunkSamples
from ..data.context_cache import add_context, open_context
from ..data.encoded_samples import with_frame_cache
from ..data.loader import SampleSpec, TrajectorySamples, stop_label_share
from ..data.normalize import ActionNormalizer
from ..data.reader import DatasetReader
from ..errors import UserError
from ..models.world_model import WorldActionModel, build_model, require_world_model
from ..recipe import Recipe
from ..weights import component_path, load_component
from .distributed import Distributed
from .loop import resume_run, run_steps
from .objective import world_action_objective
from .parallel import Placement


class TrainingDiverged(UserError):
    """A non-finite loss: training stops and the last good checkpoint stays as it was."""


@dataclass
class SftSettings:
    data: list[Path]
    out: Path
    init: Path | None = None
    vae: Path | None = None
    geometry: Path | None = None
    weights: Path | None = None  # root of the recipe's [weights] files (the pretrained DiT, VAE, VGGT-Omega)
    epochs: int | None = None  # default: stage1_epochs, or stage2_epochs with --init
    max_steps: int | None = None  # stop early (tests, interruption drills); the schedule is unchanged
    keep_checkpoints: int = 2
    extra: dict = field(default_factory=dict)


def load_frozen_encoder(model: WorldActionModel, path: Path, module: str) -> None:
    ckpt = open_checkpoint(path)
    if ckpt.config.get("module") != module:
        raise UserError(f"{path} is not a pretrained {module} checkpoint (it holds {ckpt.config.get('module')!r})")
    target = getattr(model, "vae" if module == "vae" else "geometry_encoder")
    state = ckpt.state_dict()
    try:
        target.load_state_dict(state)
    except RuntimeError as exc:
        raise UserError(f"{path} does not fit this recipe's {module} ({str(exc).splitlines()[0]})") from None


def cosine_lambda(total: int, warmup_ratio: float) -> Callable[[int], float]:
    warmup = max(1, int(round(total * warmup_ratio)))

    def f(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        progress = (step - warmup) / max(1, total - warmup)
        return 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress)))

    return f


def epoch_order(seed: int, epoch: int, n: int) -> np.ndarray:
    return np.random.default_rng([seed, 1_000 + epoch]).permutation(n)


def _normalizer_matches(a: ActionNormalizer, b: ActionNormalizer) -> bool:
    return np.allclose(a.q01, b.q01, rtol=0, atol=1e-9) and np.allclose(a.q99, b.q99, rtol=0, atol=1e-9)


class SftTrainer:
    def __init__(self, recipe: Recipe, settings: SftSettings, dist: Distributed | None = None):
        self.recipe, self.s = recipe, settings
        self.dist = dist or Distributed.single()
        self.placement = Placement.resolve(recipe.compute, self.dist)
        m, sft = recipe.model, recipe.sft
        if not settings.data:
            raise UserError("sft needs at least one --data folder")
        for flag, value in (("--max-steps", settings.max_steps), ("--epochs", settings.epochs)):
            if value is not None and value < 1:
                raise UserError(f"{flag} must be at least 1, got {value}")
        self.readers = [DatasetReader(d, recipe, kinds=("astar", "dagger")) for d in settings.data]
        self.init = open_checkpoint(settings.init) if settings.init is not None else None
        if self.init is not None:
            require_world_model(self.init, f"--init {settings.init}")
            check_compatible(self.init.recipe(f"--init {settings.init}"), recipe, f"--init {settings.init}")
            self.normalizer = ActionNormalizer.from_dict(self.init.action_stats())
        else:
            self.normalizer = self.readers[0].normalizer(m.action_scale, m.action_width)
        for reader in self.readers:
            if not _normalizer_matches(reader.normalizer(m.action_scale, m.action_width), self.normalizer):
                raise UserError(f"{reader.folder} has other action statistics than "
                                f"{'the --init checkpoint' if self.init else settings.data[0]}; train it from its own lineage")
        spec = SampleSpec.from_recipe(recipe, self.normalizer)  # with the STOP region (sft.stop_region_m)
        # under the umT5 / CLIP context, what `wnm3d encode-context` stored beside each dataset (refused when absent)
        self.contexts = [open_context(r.folder, recipe) for r in self.readers]
        self.null_text = self._null_text()
        self._load_pretrained(build_model(recipe, "meta"))  # the files checked before anything is written
        self._bases = [self._dataset(r, spec) for r in self.readers]
        self.datasets = [add_context(ds, c) for ds, c in zip(self._bases, self.contexts)]
        self.dataset = ConcatDataset(self.datasets)
        self.epochs = settings.epochs or (sft.stage2_epochs if self.init else sft.stage1_epochs)
        self.batch = sft.batch_size
        if self.batch % self.dist.world_size:
            raise UserError(f"sft.batch_size {self.batch} is not divisible by the {self.dist.world_size} processes")
        self.steps_per_epoch = max(1, len(self.dataset) // self.batch)
        self.total_steps = self.epochs * self.steps_per_epoch
        self.run_config = {
            "stage": 2 if self.init else 1,
            # where the inputs are, relative to the run folder (a record), and what they are (the identity)
            "data": [relative_location(d, settings.out) for d in settings.data],
            "data_hashes": [r.info["data_recipe_hash"] for r in self.readers],
            "data_fingerprints": [r.fingerprint for r in self.readers],
            "init": relative_location(self.init.path, settings.out) if self.init else None,
            "init_fingerprint": checkpoint_fingerprint(self.init) if self.init else None,
            "epochs": self.epochs,
            "total_steps": self.total_steps,
            "batch_size": self.batch,
            # samples whose target's first block the harness's STOP rule stops on, over the whole run
            # (exact: the draws are functions of seed, epoch and episode); the report shows the share
            "stop_labels": stop_label_share(self.datasets, self.epochs, recipe.eval),
        }

    def _null_text(self):
        """The stored null condition (umT5 of the empty prompt), which every dataset must share."""
        if self.contexts[0] is None:
            return None
        null = self.contexts[0].null_text()
        for reader, cache in zip(self.readers[1:], self.contexts[1:]):
            if not torch.equal(cache.null_text()[0], null[0]):
                raise UserError(f"{reader.folder}'s context was encoded by other umT5 weights than "
                                f"{self.readers[0].folder}'s; encode both with the same files")
        return null

    def _dataset(self, reader: DatasetReader, spec: SampleSpec):
        if reader.kind == "astar":
            return TrajectorySamples(reader, spec, seed=self.recipe.sft.seed)
        return ChunkSamples(reader, spec, seed=self.recipe.sft.seed)

    # ---- model and optimiser ----------------------------------------------------------------

    def build(self) -> None:
        recipe = self.recipe
        self.model = build_model(recipe, seed=recipe.sft.seed)
        if self.init is not None:
            self.init.load_into(self.model, f"--init {self.s.init}")
        else:
            self._load_pretrained(self.model)
            self._load_frozen()
        # the per-frame encoder cache (`wnm3d encode-frames`) where a dataset has one for these encoders
        self.datasets = [add_context(with_frame_cache(ds, self.model, recipe), c)
                         for ds, c in zip(self._bases, self.contexts)]
        self.dataset = ConcatDataset(self.datasets)
        self.model = self.placement.place(self.model.train())
        sft = recipe.sft
        self.params = self.model.trainable_parameters()
        self.optimizer = torch.optim.AdamW(self.params, lr=sft.lr, betas=sft.betas,
                                           eps=sft.eps, weight_decay=sft.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, cosine_lambda(self.total_steps, sft.warmup_ratio))

    def _load_pretrained(self, model: WorldActionModel) -> None:
        """The public checkpoints the recipe's [weights] names under ``--weights DIR`` (Wan2.2's DiT and VAE,
        VGGT-Omega's aggregator); a missing or mismatching file refuses the run in one line. On a meta-device
        model (the constructor's check, before any run starts) only names and shapes are compared."""
        if self.s.weights is None or self.init is not None:
            return
        recipe, m = self.recipe, self.recipe.model
        wanted = [("dit", model.dit, True), ("vae", model.vae, m.vae.kind == "wan2.2"),
                  ("geometry", model.geometry_encoder, m.variant == "3d" and m.geometry.kind == "vggt-omega")]
        todo = [(c, module) for c, module, applies in wanted if applies and getattr(recipe.weights, c)]
        if not todo:
            raise UserError(f"--weights {self.s.weights}: recipe {recipe.name} names no [weights] file this model "
                            f"loads (weights.dit, or weights.vae / weights.geometry for its public encoders)")
        for component, module in todo:
            load_component(recipe, component, module, component_path(recipe, component, self.s.weights))

    def _load_frozen(self) -> None:
        m = self.recipe.model
        if m.vae.kind == "embedded":
            if self.s.vae is None:
                raise UserError("the embedded VAE must be pretrained first: pass --vae (from `wnm3d pretrain-vae`)")
            load_frozen_encoder(self.model, self.s.vae, "vae")
        if m.variant == "3d" and m.geometry.kind == "embedded":
            if self.s.geometry is None:
                raise UserError("the embedded geometry encoder must be pretrained first: pass --geometry "
                                "(from `wnm3d pretrain-geo`)")
            load_frozen_encoder(self.model, self.s.geometry, "geometry")

    # ---- the loop ---------------------------------------------------------------------------

    def _restore(self, ckpt) -> None:
        self.scheduler.load_state_dict(self.placement.restore(self.model, self.optimizer, ckpt)["scheduler"])

    def _save(self, path: Path, step: int) -> None:
        self.placement.save(path, self.model, self.optimizer, {"scheduler": self.scheduler.state_dict()},
                            recipe=self.recipe, action_stats=self.normalizer.to_dict(), step=step,
                            config=self.run_config,
                            training_state={"step": step, "epoch": step // self.steps_per_epoch})

    def _batch(self, step: int) -> tuple[dict, list[int]]:
        epoch, position = divmod(step, self.steps_per_epoch)
        order = epoch_order(self.recipe.sft.seed, epoch, len(self.dataset))
        ids = order[position * self.batch : (position + 1) * self.batch].tolist()
        mine = ids[self.dist.rank :: self.dist.world_size]
        for ds in self.datasets:
            ds.set_epoch(epoch)
        return default_collate([self.dataset[i] for i in mine]), mine

    def run(self, on_step: Callable[[dict], None] = lambda rec: None) -> Path:
        self.build()
        start = resume_run(self.s.out, {"recipe_hash": self.recipe.hash, **self.run_config}, self._restore)
        return run_steps(self.s.out, start, self.total_steps, limit=self.s.max_steps, dist=self.dist,
                         every=self.recipe.sft.checkpoint_every, keep=self.s.keep_checkpoints,
                         step=self._step, save=self._save, on_record=on_step)

    def _step(self, step: int) -> dict:
        """One optimiser step; its metrics record."""
        tic = time.perf_counter()
        batch, ids = self._batch(step)
        with self.placement.autocast():
            null = None if self.null_text is None else tuple(t.to(self.placement.device) for t in self.null_text)
            loss, terms = world_action_objective(self.model, self.placement.to_device(batch), seed=self.recipe.sft.seed,
                                                 step=step, sample_ids=ids, null_text=null)
        if not torch.isfinite(loss):
            raise TrainingDiverged(f"non-finite loss {float(loss)} at step {step}; the last good checkpoint "
                                   f"in {self.s.out} is intact")
        lr = self.scheduler.get_last_lr()[0]
        grad_norm = self.placement.apply_gradients(loss, self.params, self.optimizer, self.recipe.sft.grad_clip)
        self.scheduler.step()
        return {"step": step + 1, "epoch": step // self.steps_per_epoch, "loss": self.dist.mean(float(loss.detach())),
                **{k: self.dist.mean(v) for k, v in terms.items()}, "lr": lr, "grad_norm": grad_norm,
                "samples_per_s": self.batch / max(time.perf_counter() - tic, 1e-9)}
