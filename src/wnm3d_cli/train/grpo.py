"""Stage III: Counterfactual DanceGRPO on fixed policy-visited records (paper Sec. 3.4, Appendix A.5).

One *update* is one sampling round over a condition batch:

1. ``grpo.condition_batch`` records are drawn (a permutation per epoch of the fixed record set,
   seeded by ``(seed, epoch)``) and one transition tau_k per stratum (seeded by ``(seed, update)``),
   shared by the batch.
2. Every condition gets its initial latents and exogenous SDE increments from a generator seeded
   by ``(seed, update, record)``; for each stratum H branches share them all except at tau_k
   (:func:`~wnm3d_cli.flow.samplers.counterfactual_sample`). The sampler is the 16-step reverse
   SDE with eta_v / eta_a and CFG on the video branch, as the policy samples.
3. The completed samples are scored without stepping the simulator: decoded future views for the
   visual stream (plus the flow-action bonus when a ridge is given), the decoded physical actions
   for the navigation and stopping streams (:func:`~wnm3d_cli.rewards.score_sample`); advantages
   are standardised per stream within each condition-stratum group (per chunk for the action
   streams, masked chunks excluded).
4. Gradients flow only through the intervened transitions, replayed with the full model forward.
   The strata are replayed one after another with an optimiser step each: the old densities are
   those of the sampling policy (computed once, before the first step, on the same replay path, so
   the first stratum's ratios are exactly 1), and later strata see the ratios of a policy that has
   already moved, which is where the clipped surrogate acts. With one step per sampling round
   every ratio would be exactly 1 and the clip a no-op.

The update index alone fixes the conditions, the strata and every noise, so resuming from the
newest complete checkpoint repeats the uninterrupted run exactly; conditions split across torchrun
ranks with gradients averaged as in ``sft``.
"""

from __future__ import annotations

import hashlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from ..checkpoint import check_compatible, checkpoint_fingerprint, open_checkpoint, relative_location
from ..compute import MIN_ROWS
from ..data.chunks import ChunkRows
from ..data.context_cache import ContextCache, open_context
from ..data.loader import history_indices
from ..data.normalize import ActionNormalizer
from ..data.reader import DatasetReader
from ..errors import UserError
from ..flow.samplers import counterfactual_sample, replay_log_prob
from ..flow.schedule import inference_sigmas
from ..models.world_model import WorldActionModel, build_model, require_world_model
from ..recipe import Recipe
from ..rewards import RewardRecord, load_flow_ridge, score_sample
from ..seeding import digest_seed
from ..sim.scene import Scene
from ..tasks.benchmark import open_benchmark
from .distributed import Distributed
from .grpo_objective import StratumRatios, group_advantages, group_spread, ratio_stats, stage3_loss
from .loop import resume_run, run_steps
from .parallel import Placement
from .sft import TrainingDiverged

STREAMS = ("visual", "nav", "stop")


@dataclass
class GrpoSettings:
    init: Path
    data: Path
    out: Path
    flow_ridge: Path | None = None
    max_updates: int | None = None  # stop early (tests, interruption drills); the run is unchanged
    keep_checkpoints: int = 2


@dataclass(frozen=True)
class Condition:
    """One record as Stage III uses it: the policy's inputs and the reward's references."""

    history: np.ndarray  # uint8 (K, H, W, 3)
    current: np.ndarray  # uint8 (H, W, 3): I_t
    instruction: str
    record: RewardRecord
    scene: Scene
    # under the umT5 / CLIP context, the stored encodings of the instruction and of I_t (encode-context)
    context: dict[str, torch.Tensor] | None = None


class Stage3Records:
    """The fixed record set: ``grpo.records`` chunk rows of a records dataset, chosen by seed."""

    def __init__(self, reader: DatasetReader, recipe: Recipe, context: ContextCache | None = None):
        self.reader, self.recipe, self.context = reader, recipe, context
        self.benchmark = open_benchmark(recipe)  # the records' scenes, for the rewards
        held = reader.info.get("benchmark")
        if held is not None and held != self.benchmark.version:
            raise UserError(f"{reader.folder} holds records of the {held} benchmark, not {self.benchmark.version}; "
                            f"give grpo the benchmark they came from (--benchmark, --bench-root)")
        self.rows = ChunkRows(reader)
        if len(self.rows) == 0:
            raise UserError(f"{reader.folder} holds no chunk rows: nothing for Stage III to train on")
        g = recipe.grpo
        order = np.random.default_rng([g.seed, 3]).permutation(len(self.rows))
        self.row_ids = np.sort(order[: min(g.records, len(self.rows))])

    def __len__(self) -> int:
        return len(self.row_ids)

    def condition(self, j: int) -> Condition:
        row = self.rows.row(int(self.row_ids[j]))
        episode, t = int(row["episode_index"]), int(row["frame_index"])
        k = self.recipe.model.history
        frames = self.reader.rgb(episode, np.concatenate([history_indices(t, k), [t]]))
        record = RewardRecord.from_chunk_row(row, current_frame=frames[k])
        horizon = self.recipe.model.blocks * self.recipe.model.actions_per_block
        if record.future_frames is None or len(record.future_frames) < horizon:
            raise UserError(f"record {record.label} holds fewer than {horizon} future frames")
        record.check_config(self.recipe.rewards.stopping.goal_radius_m)
        scene = self.benchmark.scene(record.scene_id)
        record.check_scene(scene)
        context = None
        if self.context is not None:
            text, mask = self.context.text(row["instruction"])
            clip = self.context.clip(self.reader._frame_index[episode][0], episode, t)
            context = {"text_embeddings": text, "text_mask": mask, "clip_tokens": clip}
        return Condition(frames[:k], frames[k], row["instruction"], record, scene, context)


def file_digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def _generator(*parts: int) -> torch.Generator:
    return torch.Generator().manual_seed(digest_seed("wnm3d-grpo/" + "/".join(str(int(p)) for p in parts), bits=63))


def latents_to_frames(model: WorldActionModel, latents: torch.Tensor, batch: int) -> np.ndarray:
    """uint8 (R, T, H, W, 3) decoded videos of latents [R, C, T', h, w], ``batch`` rows per VAE call."""
    out = []
    for i in range(0, latents.shape[0], batch):
        video = model.vae.decode(latents[i : i + batch]).float()
        out.append(model.video_to_frames(video).cpu().numpy())
    return np.concatenate(out)


class GrpoTrainer:
    def __init__(self, recipe: Recipe, settings: GrpoSettings, dist: Distributed | None = None):
        self.recipe, self.s = recipe, settings
        self.dist = dist or Distributed.single()
        self.placement = Placement.resolve(recipe.compute, self.dist)
        g = recipe.grpo
        self.init = open_checkpoint(settings.init)
        require_world_model(self.init, f"--init {settings.init}")
        check_compatible(self.init.recipe(f"--init {settings.init}"), recipe, f"--init {settings.init}")
        self.normalizer = ActionNormalizer.from_dict(self.init.action_stats())
        reader = DatasetReader(settings.data, recipe, kinds=("dagger",))
        # under the umT5 / CLIP context the records' stored context (encode-context; refused when absent) and its
        # null condition: the frozen encoders themselves are not needed, and --init holds every weight trained
        context = open_context(settings.data, recipe)
        self.null_text = None if context is None else context.null_text()
        self.records = Stage3Records(reader, recipe, context)
        self.ridge = load_flow_ridge(settings.flow_ridge, recipe) if settings.flow_ridge is not None else None
        if g.condition_batch % self.dist.world_size:
            raise UserError(f"grpo.condition_batch {g.condition_batch} is not divisible by the "
                            f"{self.dist.world_size} processes")
        self.batches_per_epoch = max(1, len(self.records) // g.condition_batch)
        if len(self.records) < g.condition_batch:
            raise UserError(f"{settings.data} holds {len(self.records)} records, fewer than grpo.condition_batch "
                            f"{g.condition_batch}")
        self.run_config = {
            "stage": 3,
            # where the inputs are, relative to the run folder (a record), and what they are (the identity)
            "init": relative_location(self.init.path, settings.out),
            "init_step": self.init.step,
            "init_stage": self.init.config.get("stage"),
            "init_fingerprint": checkpoint_fingerprint(self.init),
            "data": relative_location(settings.data, settings.out),
            "data_hash": reader.info["data_recipe_hash"],
            "data_fingerprint": reader.fingerprint,
            "records": len(self.records),
            "flow_ridge": None if settings.flow_ridge is None else file_digest(settings.flow_ridge),
            "total_steps": g.updates,
        }
        if context is not None:  # which umT5 / CLIP files encoded the records' context
            self.run_config["context_encoders"] = context.info["key"]["encoders"]

    # ---- model and optimiser ----------------------------------------------------------------

    def build(self) -> None:
        g = self.recipe.grpo
        self.model = build_model(self.recipe, seed=g.seed)
        self.init.load_into(self.model, f"--init {self.s.init}")
        self.model = self.placement.place(self.model.train())
        self.params = self.model.trainable_parameters()
        self.optimizer = torch.optim.AdamW(self.params, lr=g.lr, betas=g.betas, eps=g.eps,
                                           weight_decay=g.weight_decay)

    def _save(self, path: Path, update: int) -> None:
        self.placement.save(path, self.model, self.optimizer, {}, recipe=self.recipe,
                            action_stats=self.normalizer.to_dict(), step=update, config=self.run_config,
                            training_state={"step": update})

    # ---- one update -------------------------------------------------------------------------

    def conditions_of(self, update: int) -> list[int]:
        """Global record indices of this update's condition batch."""
        g = self.recipe.grpo
        epoch, position = divmod(update, self.batches_per_epoch)
        order = np.random.default_rng([g.seed, 2_000 + epoch]).permutation(len(self.records))
        return order[position * g.condition_batch : (position + 1) * g.condition_batch].tolist()

    def taus_of(self, update: int) -> list[int]:
        rng = np.random.default_rng([self.recipe.grpo.seed, 5_000 + update])
        return [int(rng.choice(np.asarray(s))) for s in self.recipe.grpo.strata]

    def _noise(self, update: int, ids: list[int]):
        """Per condition: initial latents, the shared increments, and each stratum's branch increments."""
        m, g, model = self.recipe.model, self.recipe.grpo, self.model
        video_shape = (m.vae.latent_channels, *model.latent_shape)
        action_shape = (m.blocks * m.actions_per_block, m.action_width)
        steps, strata, h = self.recipe.flow.sample_steps, len(g.strata), g.branches
        per = []
        for rid in ids:
            gen = _generator(g.seed, update, rid)
            draw = lambda: (torch.randn(video_shape, generator=gen), torch.randn(action_shape, generator=gen))  # noqa: E731
            init = draw()
            shared = [draw() for _ in range(steps)]
            branch = [[draw() for _ in range(h)] for _ in range(strata)]
            per.append((init, shared, branch))
        device = self.placement.device  # drawn on the CPU: the same noise on any device
        stack = lambda pairs: (torch.stack([p[0] for p in pairs]).to(device), torch.stack([p[1] for p in pairs]).to(device))  # noqa: E731
        init = stack([p[0] for p in per])
        shared = [stack([p[1][i] for p in per]) for i in range(steps)]
        branch = [stack([p[2][k][b] for b in range(h) for p in per]) for k in range(strata)]  # row b * N + n
        return init, shared, branch

    @dataclass(frozen=True)
    class Inputs:
        """A condition batch's frozen encodings, computed once per update."""

        features: object  # geometry levels (3-D) or history latents (2-D)
        context: dict  # WorldActionModel.encode_context's inputs (the embedded encoders' or the stored umT5 / CLIP)
        block0: torch.Tensor

    def _inputs(self, conds: list[Condition]) -> "GrpoTrainer.Inputs":
        """Encoded in a batch of at least MIN_ROWS (CPU convolutions round a lone row differently),
        so a condition's encodings do not depend on how many conditions its rank holds."""
        model, n = self.model, len(conds)
        padded = list(conds) + [conds[0]] * max(0, MIN_ROWS - n)
        with torch.no_grad():
            device = self.placement.device
            history = torch.from_numpy(np.stack([c.history for c in padded])).to(device)
            image = model.frame_to_image(torch.from_numpy(np.stack([c.current for c in padded])).to(device))
            features = model.prefix_features(model.frames_to_video(history))
            features = [f[:n] for f in features] if isinstance(features, (list, tuple)) else features[:n]
            if model.embedded_context:
                tokens, mask = model.tokenize([c.instruction for c in padded])
                context = {"current_frame": image[:n], "tokens": tokens[:n], "token_mask": mask[:n]}
            else:
                context = {key: torch.stack([c.context[key] for c in conds]).to(device)
                           for key in ("text_embeddings", "text_mask", "clip_tokens")}
                context["null_text_embeddings"], context["null_text_mask"] = (t.to(device) for t in self.null_text)
            return self.Inputs(features, context, model.encode_current(image)[:n])

    def _condition(self, x: "GrpoTrainer.Inputs"):
        """Prefix C_t and context G_t (differentiable where their modules are trainable)."""
        return self.model.prefix_from_features(x.features), self.model.encode_context(**x.context)

    def _replay(self, prefix, context, transition):
        """(logp_video [R], logp_action [R, B]) of a recorded transition under the current weights."""
        flow, g, h = self.recipe.flow, self.recipe.grpo, self.recipe.grpo.branches
        fn, ufn = self.model.paired_velocity_fns(prefix.repeat(h, 1, 1), context.repeat(h), flow.cfg_scale,
                                      differentiable=True)
        return replay_log_prob(fn, transition, blocks=self.model.blocks, eta_video=g.eta_visual,
                               eta_action=g.eta_action, action_dims=self.recipe.model.action_dims,
                               cfg_scale=flow.cfg_scale, uncond_fn=ufn, guide_action=flow.guide_actions,
                               reduction=g.log_prob_reduction)

    def _sample(self, update: int, ids: list[int], prefix, context, block0, taus: list[int]):
        """The counterfactual groups of this update (call under no_grad)."""
        flow, g, model = self.recipe.flow, self.recipe.grpo, self.model
        h = g.branches
        (video_init, action_init), shared, branch = self._noise(update, ids)
        fn, ufn = model.paired_velocity_fns(prefix, context, flow.cfg_scale)
        bfn, bufn = model.paired_velocity_fns(prefix.repeat(h, 1, 1), context.repeat(h), flow.cfg_scale)
        return counterfactual_sample(
            fn, bfn, video_init, action_init, inference_sigmas(flow.sample_steps, flow.shift), shared, taus,
            branch, branches=h, blocks=model.blocks, eta_video=g.eta_visual, eta_action=g.eta_action,
            action_dims=self.recipe.model.action_dims, cfg_scale=flow.cfg_scale, uncond_fn=ufn,
            branch_uncond_fn=bufn, guide_action=flow.guide_actions, video_block0=block0,
            reduction=g.log_prob_reduction)

    def _score(self, conds: list[Condition], trajectory) -> dict[str, np.ndarray]:
        """Reward arrays of one stratum: visual [N, H], nav/stop [N, H, B], nav_valid [N, H, B], actions."""
        n, h = len(conds), self.recipe.grpo.branches
        with torch.no_grad():
            frames = latents_to_frames(self.model, trajectory.video, self.recipe.grpo.decode_batch)
        actions = self.normalizer.decode_actions(trajectory.action.float().cpu().numpy())
        blocks = self.model.blocks
        out = {"visual": np.zeros((n, h)), "nav": np.zeros((n, h, blocks)), "nav_valid": np.zeros((n, h, blocks), bool),
               "stop": np.zeros((n, h, blocks)), "actions": actions.reshape(h, n, *actions.shape[1:]).swapaxes(0, 1)}
        for b in range(h):
            for i, c in enumerate(conds):
                r = b * n + i
                s = score_sample(frames[r, 1:], actions[r], c.record, c.scene, self.recipe, self.ridge)
                out["visual"][i, b] = s.visual
                out["nav"][i, b], out["nav_valid"][i, b], out["stop"][i, b] = s.navigation, s.navigation_valid, s.stopping
        return out

    def update(self, update: int) -> dict:
        g, dist = self.recipe.grpo, self.dist
        tic = time.perf_counter()
        ids = self.conditions_of(update)[dist.rank :: dist.world_size]
        conds = [self.records.condition(j) for j in ids]
        taus = self.taus_of(update)
        autocast = self.placement.autocast
        with torch.no_grad(), autocast():
            x = self._inputs(conds)
            prefix, context = self._condition(x)
            trajectories = self._sample(update, ids, prefix, context, x.block0, taus)
            old = [self._replay(prefix, context, t.transitions[0]) for t in trajectories]
        with autocast():
            scores = [self._score(conds, t) for t in trajectories]
        # rows h * N + n, as the sampler lays them out
        device = self.placement.device
        rows = lambda a: torch.from_numpy(np.ascontiguousarray(np.swapaxes(a, 0, 1).reshape(-1, *a.shape[2:]))).float().to(device)  # noqa: E731
        advantages = [{"visual": rows(group_advantages(s["visual"], eps=g.adv_eps)),
                       "nav": rows(group_advantages(s["nav"], s["nav_valid"], eps=g.adv_eps)),
                       "stop": rows(group_advantages(s["stop"], eps=g.adv_eps))} for s in scores]
        logs: dict[str, list[float]] = {}
        for k, t in enumerate(trajectories):
            with autocast():
                new_v, new_a = self._replay(*self._condition(x), t.transitions[0])
            ratios = StratumRatios(torch.exp(new_v - old[k][0]), torch.exp(new_a - old[k][1]))
            loss, terms = stage3_loss(ratios, advantages[k]["visual"], advantages[k]["nav"], advantages[k]["stop"], g)
            if not torch.isfinite(loss):
                raise TrainingDiverged(f"non-finite Stage-III loss at update {update}, stratum {k}; the last good "
                                       f"checkpoint in {self.s.out} is intact")
            grad_norm = self.placement.apply_gradients(loss, self.params, self.optimizer, g.grad_clip)
            for key, value in {"loss": float(loss.detach()), **terms, **ratio_stats(ratios, g),
                               "grad_norm": grad_norm}.items():
                logs.setdefault(key, []).append(value)
        record = {"update": update + 1, "taus": taus, "lr": g.lr, **{k: float(np.mean(v)) for k, v in logs.items()}}
        record.update(self._diagnostics(scores))
        record = {k: (dist.mean(v) if isinstance(v, float) else v) for k, v in record.items()}
        for q in STREAMS:
            total, count = record.pop(f"{q}_reward_sum"), record.pop(f"{q}_reward_count")
            record[f"{q}_reward_mean"] = total / count if count else 0.0
        samples = len(taus) * g.branches * g.condition_batch
        record["samples_per_s"] = samples / max(time.perf_counter() - tic, 1e-9)
        return record

    def _diagnostics(self, scores: list[dict]) -> dict[str, float]:
        """Per stream: mean reward, mean within-group std, fraction of zero-spread groups; action diversity."""
        out = {}
        for q in STREAMS:
            valid = [s.get(f"{q}_valid") for s in scores]
            reward = np.concatenate([s[q].reshape(s[q].shape[0], s[q].shape[1], -1) for s in scores])
            mask = None if valid[0] is None else np.concatenate([v.reshape(v.shape[0], v.shape[1], -1) for v in valid])
            kept = reward if mask is None else reward[mask]
            # sums and counts, not means: ranks hold different numbers of valid chunks
            out[f"{q}_reward_sum"], out[f"{q}_reward_count"] = float(kept.sum()), float(kept.size)
            out[f"{q}_group_std"], out[f"{q}_zero_spread"] = group_spread(reward, mask)
        actions = np.concatenate([s["actions"] for s in scores])  # [N * strata, H, 32, 3]
        out["action_diversity"] = float(actions.std(axis=1).mean())
        return out

    # ---- the loop ---------------------------------------------------------------------------

    def run(self, on_update: Callable[[dict], None] = lambda rec: None) -> Path:
        self.build()
        start = resume_run(self.s.out, {"recipe_hash": self.recipe.hash, **self.run_config},
                           lambda ckpt: self.placement.restore(self.model, self.optimizer, ckpt))
        g = self.recipe.grpo
        return run_steps(self.s.out, start, g.updates, limit=self.s.max_updates, dist=self.dist, every=g.checkpoint_every,
                         keep=self.s.keep_checkpoints, step=self.update, save=self._save, on_record=on_update,
                         key="update")
