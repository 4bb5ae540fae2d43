"""World-action model speed on this CPU, as a fraction of the machine's own matmul throughput.

Target: the training step and a 16-step batched sampling call each reach >= 30% of the peak
fp32 matmul rate measured in the same run. Model FLOPs are counted by
``torch.utils.flop_counter.FlopCounterMode`` (matmuls, convolutions, attention) over one run of the
workload; peak is a large square fp32 matmul timed before and after each workload (the higher
value is used, so the ratio is conservative).

What FlopCounterMode is told beyond its own table: the CPU kernels that PyTorch dispatches to on
this machine but that torch's formula table (written for CUDA) leaves out, so they would count
zero. ``_scaled_dot_product_flash_attention_for_cpu`` and its backward (every
``F.scaled_dot_product_attention`` on CPU: counted with torch's own SDPA formulas, dense, as on
CUDA) and ``mkldnn_convolution`` (the oneDNN call ``CausalConv3d`` makes for a batch of one, which
the frozen encoders run per sample: torch's convolution formula). Rows print the attention share
and the ratio without it (``ratio_no_attention``: matmuls and convolutions only), so figures from
before attention was counted stay comparable.

Workloads (the ``cpu`` recipe unless --recipe):

- ``train_step``: one optimiser step of Stage I: frozen VAE / geometry encoder (no gradient) on the
  history and the 33-frame clip, adapter (or 2-D prefix), context encoders, DiT forward, the
  world-action loss, backward and AdamW.
- ``train_step_dit``: the same step with the frozen encoders' outputs given (what a trainer that
  caches latents runs): prefix module, context encoders, DiT, loss, backward, AdamW.
- ``sample``: the 16-step ODE sampler with CFG 5 for a batch of conditions (prefix, context and
  V_0 given): the prefix stream is run once per branch, then two velocity calls per step over
  the noisy tokens.
- ``policy_step``: ``sample`` plus encoding its conditions (geometry encoder + adapter or VAE
  history, context encoders, VAE of I_t): one replanning step of the policy.
- ``stage1`` (alone: ``--workloads stage1``): Stage-I samples per CPU-second of one step through
  the trainer's objective, in interleaved rounds: ``today`` (the recipe with causal clip latents
  and cross-view geometry, the frozen encoders in the step), ``uncached`` (the recipe as it is,
  no cache) and ``cached`` (the batch as read from ``wnm3d encode-frames`` rows); it prints each
  round and the median ratios (the issue's target: cached >= 2x today). Loader work (JPEG
  decoding, reading cache rows) is not in it.

The machine is shared: besides wall-clock ratios the script prints ratios of FLOPs per CPU-second
(process CPU time), which other processes disturb less. Compare rows of one run only.

    .venv/bin/python benchmarks/bench_model.py [--recipe cpu] [--variant 3d] [--threads 1,2]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import torch
from torch.utils.flop_counter import FlopCounterMode, conv_flop_count, sdpa_backward_flop_count, sdpa_flop_count

from wnm3d_cli.flow.loss import make_flow_batch, world_action_loss
from wnm3d_cli.flow.samplers import ode_sample
from wnm3d_cli.flow.schedule import inference_sigmas, sample_block_indices
from wnm3d_cli.models.world_model import build_model
from wnm3d_cli.recipe import load_recipe

TARGET_RATIO = 0.30


def timed(fn, repeats: int) -> tuple[float, float]:
    """Best (wall, cpu) seconds of ``repeats`` calls."""
    best_wall = best_cpu = float("inf")
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        best_wall = min(best_wall, time.perf_counter() - w)
        best_cpu = min(best_cpu, time.process_time() - c)
    return best_wall, best_cpu


def matmul_peak(n: int = 3072, repeats: int = 3) -> tuple[float, float]:
    """(FLOP/s per wall second, FLOP/s per CPU second) of an n x n x n fp32 matmul."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    a @ b
    wall, cpu = timed(lambda: a @ b, repeats)
    flops = 2.0 * n ** 3
    return flops / wall, flops / cpu


def _cpu_sdpa_flop(query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_flop_count(query, key, value)


def _cpu_sdpa_backward_flop(grad_out, query, key, value, *args, out_shape=None, **kwargs) -> int:
    return sdpa_backward_flop_count(grad_out, query, key, value)


def _mkldnn_conv_flop(x, weight, *args, out_shape=None, **kwargs) -> int:
    return conv_flop_count(x, weight, out_shape, transposed=False)


_aten = torch.ops.aten
ATTENTION_OPS = (_aten._scaled_dot_product_flash_attention_for_cpu,
                 _aten._scaled_dot_product_flash_attention_for_cpu_backward)
CPU_FLOPS = {  # see the module docstring
    _aten._scaled_dot_product_flash_attention_for_cpu: _cpu_sdpa_flop,
    _aten._scaled_dot_product_flash_attention_for_cpu_backward: _cpu_sdpa_backward_flop,
    _aten.mkldnn_convolution: _mkldnn_conv_flop,
}


def count_flops(fn) -> tuple[int, int]:
    """(all FLOPs, of which attention) of one call of ``fn``."""
    with FlopCounterMode(display=False, custom_mapping=CPU_FLOPS) as counter:
        fn()
    per_op = counter.get_flop_counts()["Global"]
    attention = sum(per_op.get(op, 0) for op in ATTENTION_OPS)
    return counter.get_total_flops(), attention


def synthetic_batch(recipe, model, batch: int, generator: torch.Generator) -> dict:
    m = recipe.model
    h, w = recipe.sim.height, recipe.sim.width
    words = "walk past the red sofa into the kitchen then turn left and stop by the fridge".split()
    texts = [" ".join(words[: 4 + (i % len(words))]) for i in range(batch)]
    ids, mask = model.tokenize(texts) if model.context_encoder is not None else (None, None)
    actions = torch.zeros(batch, m.blocks * m.actions_per_block, m.action_width)
    actions[..., : m.action_dims] = torch.rand(batch, actions.shape[1], m.action_dims, generator=generator) * 2 - 1
    return {
        "history": torch.rand(batch, 3, m.history, h, w, generator=generator) * 2 - 1,
        "video": torch.rand(batch, 3, model.video_frames, h, w, generator=generator) * 2 - 1,
        "ids": ids, "mask": mask, "actions": actions,
    }


def make_train_step(recipe, model, data: dict, cached: bool, generator: torch.Generator):
    m = recipe.model
    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=recipe.sft.lr, betas=recipe.sft.betas,
                                  eps=recipe.sft.eps, weight_decay=recipe.sft.weight_decay)
    action_mask = torch.zeros(m.action_width)
    action_mask[: m.action_dims] = 1.0
    batch = data["video"].shape[0]
    if cached:  # what the frozen encoders would have produced, computed once outside the step
        with torch.no_grad():
            latents = model.encode_video(data["video"])
            if model.variant == "3d":
                from wnm3d_cli.models.geometry import prepare_geometry_input
                levels = model.geometry_encoder(prepare_geometry_input(data["history"].transpose(1, 2),
                                                                      m.geometry.image_size), heads=False).levels
            else:
                history_latents = model.vae.encode(data["history"])

    def step() -> None:
        if cached:
            video = latents
            prefix = model.adapter(levels) if model.variant == "3d" else model.prefix2d(history_latents)
        else:
            video = model.encode_video(data["video"])
            prefix = model.encode_prefix(data["history"])
        context = model.encode_context(data["video"][:, :, 0], data["ids"], data["mask"])
        indices = sample_block_indices(batch, m.blocks, generator=generator)
        fb = make_flow_batch(video, data["actions"], indices, actions_per_block=m.actions_per_block,
                             shift=recipe.flow.shift, T=recipe.flow.train_timesteps, generator=generator)
        v_video, v_action = model.velocity(prefix, context, fb.video_noisy, fb.action_noisy, fb.sigma_blocks)
        loss, _ = world_action_loss(v_video, fb.video_target, fb.weight_blocks, v_action, fb.action_target,
                                    fb.weight_blocks[:, 1:], action_mask, recipe.flow.action_loss_weight,
                                    action_reduction=recipe.flow.action_loss_reduction)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def make_sample(recipe, model, data: dict, generator: torch.Generator, encode: bool):
    """The 16-step CFG sampler call; with ``encode`` also the prefix/context/V_0 encoding before it."""
    m = recipe.model
    sigmas = inference_sigmas(recipe.flow.sample_steps, recipe.flow.shift, recipe.flow.train_timesteps)
    current = data["video"][:, :, 0]

    def condition():
        return (model.encode_prefix(data["history"]), model.encode_context(current, data["ids"], data["mask"]),
                model.encode_current(current))

    with torch.no_grad():
        fixed = None if encode else condition()

    @torch.no_grad()
    def sample() -> None:
        prefix, context, block0 = condition() if encode else fixed
        fn, uncond = model.guided_velocity_fns(prefix, context, recipe.flow.cfg_scale)
        batch = current.shape[0]
        video0 = torch.randn(batch, m.vae.latent_channels, *model.latent_shape, generator=generator)
        action0 = torch.randn(batch, m.blocks * m.actions_per_block, m.action_width, generator=generator)
        ode_sample(fn, video0, action0, sigmas, blocks=m.blocks, cfg_scale=recipe.flow.cfg_scale,
                   uncond_fn=uncond, video_block0=block0)

    return sample


def measure(name: str, fn, threads: int, repeats: int, extra: dict) -> dict:
    torch.set_num_threads(threads)
    fn()  # warm-up (allocator, kernels, caches)
    flops, attention = count_flops(fn)
    peak_before = matmul_peak()
    wall, cpu = timed(fn, repeats)
    peak_after = matmul_peak()
    peak_wall = max(peak_before[0], peak_after[0])
    peak_cpu = max(peak_before[1], peak_after[1])
    achieved, achieved_cpu = flops / wall, flops / cpu
    ratio = achieved / peak_wall
    return {
        "workload": name, "threads": threads, **extra, "gflop": round(flops / 1e9, 3),
        "gflop_attention": round(attention / 1e9, 3),
        "wall_s": round(wall, 4), "cpu_s": round(cpu, 4),
        "achieved_gflops": round(achieved / 1e9, 2), "peak_gflops": round(peak_wall / 1e9, 2),
        "ratio": round(ratio, 3), "ratio_no_attention": round((flops - attention) / wall / peak_wall, 3),
        "achieved_gflops_per_cpu_s": round(achieved_cpu / 1e9, 2), "peak_gflops_per_cpu_s": round(peak_cpu / 1e9, 2),
        "ratio_cpu_time": round(achieved_cpu / peak_cpu, 3),
        "ratio_cpu_time_no_attention": round((flops - attention) / cpu / peak_cpu, 3),
        "target_ratio": TARGET_RATIO, "meets_target": ratio >= TARGET_RATIO,
    }


def uncached_recipe(recipe):
    """The recipe as it was before the per-frame cache (issue 22): causal clip latents, cross-view
    geometry, float32 features; everything else, sizes included, unchanged."""
    m = recipe.model
    return replace(recipe, model=replace(m, vae=replace(m.vae, clip_latents="causal"),
                                         geometry=replace(m.geometry, cross_view=True, feature_dtype="float32")))


def make_stage1_step(recipe, model, data: dict, mode: str):
    """One Stage-I optimiser step through the trainer's own objective (train/objective.py).

    ``mode``: ``"frames"`` (the frozen encoders run in the step, as without a cache) or
    ``"cached"`` (the batch carries ``video_latents`` / ``history_levels``, as a batch read from
    ``wnm3d encode-frames`` rows does; computed once here, outside the timing).
    """
    from wnm3d_cli.train.objective import world_action_objective

    optimizer = torch.optim.AdamW(model.trainable_parameters(), lr=recipe.sft.lr, betas=recipe.sft.betas,
                                  eps=recipe.sft.eps, weight_decay=recipe.sft.weight_decay)
    batch = dict(data)
    if mode == "cached":
        video = torch.cat([data["current"][:, None], data["future"]], dim=1).permute(0, 4, 1, 2, 3).float() / 127.5 - 1
        batch["video_latents"] = model.encode_video(video)
        del batch["future"]
        if model.variant == "3d":
            history = data["history"].permute(0, 4, 1, 2, 3).float() / 127.5 - 1
            batch["history_levels"] = torch.stack(model.prefix_features(history), dim=2)
            del batch["history"]
    counter = iter(range(10**9))

    def step() -> None:
        loss, _ = world_action_objective(model, batch, seed=0, step=next(counter), sample_ids=list(range(len(data["t"]))))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def stage1_batch(recipe, model, batch: int, generator: torch.Generator) -> dict:
    """A loader-shaped Stage-I batch (uint8 frames, instruction strings), synthetic."""
    m, h, w = recipe.model, recipe.sim.height, recipe.sim.width
    words = "walk past the red sofa into the kitchen then turn left and stop by the fridge".split()
    frames = lambda *lead: torch.randint(0, 256, (*lead, h, w, 3), generator=generator, dtype=torch.uint8)  # noqa: E731
    actions = torch.zeros(batch, m.blocks * m.actions_per_block, m.action_width)
    actions[..., : m.action_dims] = torch.rand(batch, actions.shape[1], m.action_dims, generator=generator) * 2 - 1
    mask = torch.zeros(batch, m.action_width)
    mask[:, : m.action_dims] = 1.0
    return {"history": frames(batch, m.history), "current": frames(batch), "future": frames(batch, model.video_frames - 1),
            "actions": actions, "action_mask": mask, "t": torch.arange(batch),
            "instruction": [" ".join(words[: 4 + (i % len(words))]) for i in range(batch)]}


def stage1_throughput(recipe, threads: int, batch: int, repeats: int) -> None:
    """Stage-I samples per CPU-second: today's step (frozen encoders in the step, the recipe before
    the cache), the same recipe's step without a cache, and with one; rounds interleave the three,
    so each round's ratios are of one machine state."""
    import statistics

    torch.set_num_threads(threads)
    today_recipe = uncached_recipe(recipe)
    generator = torch.Generator().manual_seed(0)
    today = build_model(today_recipe, "cpu", seed=0).train()
    new = build_model(recipe, "cpu", seed=0).train()
    data = stage1_batch(recipe, new, batch, generator)
    steps = {"today": make_stage1_step(today_recipe, today, data, "frames"),
             "uncached": make_stage1_step(recipe, new, data, "frames"),
             "cached": make_stage1_step(recipe, new, data, "cached")}
    for fn in steps.values():
        fn()  # warm-up
    rounds = []
    for r in range(repeats):
        cpu = {name: timed(fn, 1)[1] for name, fn in steps.items()}
        row = {"workload": "stage1_round", "round": r, "threads": threads, "batch": batch,
               **{f"{k}_samples_per_cpu_s": round(batch / v, 3) for k, v in cpu.items()},
               "cached_over_today": round(cpu["today"] / cpu["cached"], 3),
               "uncached_over_today": round(cpu["today"] / cpu["uncached"], 3)}
        rounds.append(row)
        print(json.dumps(row), flush=True)
    ratios = [row["cached_over_today"] for row in rounds]
    summary = {"workload": "stage1_samples_per_cpu_s", "recipe": recipe.name, "variant": recipe.model.variant,
               "threads": threads, "batch": batch, "repeats": repeats,
               **{f"{k}_median": statistics.median(row[f"{k}_samples_per_cpu_s"] for row in rounds)
                  for k in steps},
               "cached_over_today_median": statistics.median(ratios), "cached_over_today_min": min(ratios),
               "cached_over_today_max": max(ratios),
               "uncached_over_today_median": statistics.median(row["uncached_over_today"] for row in rounds),
               "target_ratio": 2.0, "meets_target": statistics.median(ratios) >= 2.0}
    print(json.dumps(summary), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="cpu")
    parser.add_argument("--variant", default=None, choices=[None, "3d", "2d"])
    parser.add_argument("--threads", default=str(torch.get_num_threads()),
                        help="comma-separated thread counts, e.g. 1,2")
    parser.add_argument("--train-batch", type=int, default=None, help="default: the recipe's sft.batch_size")
    parser.add_argument("--sample-batch", type=int, default=None, help="default: the recipe's grpo.condition_batch")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workloads", default="train_step,train_step_dit,sample,policy_step")
    parser.add_argument("--stage1-repeats", type=int, default=5, help="rounds of the stage1 comparison")
    args = parser.parse_args()
    if args.workloads == "stage1":  # the per-frame cache's throughput figure only (issue 22)
        recipe = load_recipe(args.recipe, args.variant)
        for threads in [int(t) for t in args.threads.split(",")]:
            stage1_throughput(recipe, threads, args.train_batch or recipe.sft.batch_size, args.stage1_repeats)
        return

    recipe = load_recipe(args.recipe, args.variant)
    model = build_model(recipe, "cpu", seed=0).train()
    generator = torch.Generator().manual_seed(0)
    train_batch = args.train_batch or recipe.sft.batch_size
    sample_batch = args.sample_batch or recipe.grpo.condition_batch
    wanted = args.workloads.split(",")
    train_data = synthetic_batch(recipe, model, train_batch, generator)
    sample_data = synthetic_batch(recipe, model, sample_batch, generator)
    extra = {"recipe": recipe.name, "variant": recipe.model.variant, "tokens": model.layout.total}
    for threads in [int(t) for t in args.threads.split(",")]:
        if "train_step" in wanted:
            step = make_train_step(recipe, model, train_data, cached=False, generator=generator)
            print(json.dumps(measure("train_step", step, threads, args.repeats, {**extra, "batch": train_batch})),
                  flush=True)
        if "train_step_dit" in wanted:
            step = make_train_step(recipe, model, train_data, cached=True, generator=generator)
            print(json.dumps(measure("train_step_dit", step, threads, args.repeats, {**extra, "batch": train_batch})),
                  flush=True)
        for name, encode in (("sample", False), ("policy_step", True)):
            if name not in wanted:
                continue
            model.eval()
            sample = make_sample(recipe, model, sample_data, generator, encode)
            print(json.dumps(measure(name, sample, threads, args.repeats,
                                     {**extra, "batch": sample_batch, "steps": recipe.flow.sample_steps,
                                      "cfg_scale": recipe.flow.cfg_scale})), flush=True)
            model.train()

if __name__ == "__main__":
    main()
