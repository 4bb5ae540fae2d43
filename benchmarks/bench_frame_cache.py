"""What the per-frame encoder cache costs and what its windowed VAE latents lose (issue 22, item 1).

Prints JSON lines:

- ``vae_windows``: on held-out A* clips of 1 + B*N_v frames (episodes 9 mod 10, as pretraining
  holds out), the pretrained VAE's reconstruction PSNR of the clip decoded from its causal latents
  (the paper's, ``model.vae.clip_latents = "causal"``) and from its windowed ones (each latent
  from its own 5 frames), and how far the two latent sets are apart;
- ``encode_cost``: CPU milliseconds per frame of ``wnm3d encode-frames`` (one VAE window, one
  per-view geometry pass) and the cache's bytes per frame, beside the per-sample frozen cost it
  replaces, and the Stage-I sample count from which the cache pays for itself;
- ``loader_cost`` (when DATA has a finished ``encoded/``): the loader's CPU ms per sample,
  decoding every frame against reading the cache rows.

    .venv/bin/python benchmarks/bench_frame_cache.py --recipe cpu --data runs/cpu/data/astar \\
        --vae runs/cpu/ckpt/vae [--geometry runs/cpu/ckpt/geometry] [--clips 32]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from wnm3d_cli.data.encode_frames import encode_episode, load_encoder
from wnm3d_cli.data.loader import future_indices
from wnm3d_cli.data.reader import DatasetReader
from wnm3d_cli.models.frame_features import unit_frames, windowed_clip_latents
from wnm3d_cli.models.geometry import prepare_geometry_input
from wnm3d_cli.recipe import load_recipe
from wnm3d_cli.train.pretrain import psnr


def held_out_clips(reader: DatasetReader, length: int, count: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    held = [e for e in reader.episode_indices() if e % 10 == 9]
    for e in rng.choice(held, size=min(count, len(held)), replace=False):
        n = len(reader.poses(int(e)))
        t = int(rng.integers(0, n))
        idx = np.concatenate([[t], future_indices(t, length - 1, n)])
        yield unit_frames(torch.from_numpy(reader.rgb(int(e), idx))).transpose(0, 1)[None]  # [1, 3, T, H, W]


@torch.no_grad()
def vae_windows(recipe, reader, vae, clips: int) -> dict:
    m = recipe.model
    length = 1 + m.blocks * m.frames_per_block
    p_causal, p_windowed, gaps, norms = [], [], [], []
    for clip in held_out_clips(reader, length, clips):
        causal, windowed = vae.encode(clip), windowed_clip_latents(vae, clip)
        frames01 = lambda v: ((v + 1) / 2)[0].transpose(0, 1)  # noqa: E731  [T, 3, H, W]
        truth = frames01(clip)
        p_causal.append(float(psnr(frames01(vae.decode(causal)), truth).clamp(max=100).mean()))
        p_windowed.append(float(psnr(frames01(vae.decode(windowed)), truth).clamp(max=100).mean()))
        gaps.append(float((causal - windowed)[:, :, 1:].pow(2).mean().sqrt()))
        norms.append(float(causal[:, :, 1:].pow(2).mean().sqrt()))
    return {"workload": "vae_windows", "clips": len(p_causal), "frames_per_clip": length,
            "psnr_causal_db": round(float(np.mean(p_causal)), 3), "psnr_windowed_db": round(float(np.mean(p_windowed)), 3),
            "latent_rms_gap": round(float(np.mean(gaps)), 4), "latent_rms": round(float(np.mean(norms)), 4)}


@torch.no_grad()
def encode_cost(recipe, reader, vae, geometry, episodes: int) -> dict:
    m = recipe.model
    frames = 0
    cpu = {"window": 0.0, "views": 0.0}
    size = 0
    for e in reader.episode_indices()[:episodes]:
        rgb = reader.rgb(e, np.arange(len(reader.poses(e))))
        frames += len(rgb)
        for part, (vv, gg, windows) in (("window", (vae, None, True)), ("views", (vae, geometry, False))):
            if part == "views" and geometry is None:
                continue
            c = time.process_time()
            rows = encode_episode(rgb, vv, gg, m.vae.temporal_stride, m.geometry.feature_dtype, windows)
            cpu[part] += time.process_time() - c
            size += sum(t.numel() * t.element_size() for t in rows.values())
    # the frozen work a cache replaces, per Stage-I sample, under today's recipe (causal, cross-view)
    clip = torch.rand(1, 3, 1 + m.blocks * m.frames_per_block, recipe.sim.height, recipe.sim.width) * 2 - 1
    history = torch.rand(1, m.history, 3, recipe.sim.height, recipe.sim.width) * 2 - 1
    vae.encode(clip)
    c = time.process_time()
    for _ in range(3):
        vae.encode(clip)
    per_sample_vae = (time.process_time() - c) / 3
    per_sample_geo = None
    if geometry is not None:
        cross = type(geometry)(replace(m.geometry, cross_view=True))
        cross.load_state_dict(geometry.state_dict())
        x = prepare_geometry_input(history, m.geometry.image_size)
        cross(x, heads=False)
        c = time.process_time()
        for _ in range(3):
            cross(x, heads=False)
        per_sample_geo = (time.process_time() - c) / 3
    per_frame = sum(cpu.values()) / frames
    per_sample = per_sample_vae + (per_sample_geo or 0.0)
    return {"workload": "encode_cost", "frames": frames, "window_ms_per_frame": round(1e3 * cpu["window"] / frames, 2),
            "views_ms_per_frame": round(1e3 * cpu["views"] / frames, 2), "cache_kb_per_frame": round(size / frames / 1e3, 1),
            "replaced_ms_per_sample_vae": round(1e3 * per_sample_vae, 1),
            "replaced_ms_per_sample_geometry": None if per_sample_geo is None else round(1e3 * per_sample_geo, 1),
            "dataset_frames": reader.info["counts"]["frames"],
            "break_even_samples": round(reader.info["counts"]["frames"] * per_frame / per_sample)}


def loader_cost(recipe, reader, vae_path: Path, geometry_path: Path | None, samples: int) -> dict | None:
    """CPU ms per sample of the loader alone: decoding a sample's 42 frames (today) against reading
    its cache rows and decoding I_t (the dataset needs a finished ``encoded/``)."""
    from wnm3d_cli.data.encoded_samples import with_frame_cache
    from wnm3d_cli.data.loader import SampleSpec, TrajectorySamples
    from wnm3d_cli.models.world_model import build_model

    model = build_model(recipe, seed=0)
    model.vae.load_state_dict(load_encoder(recipe, vae_path, "vae").state_dict())
    if model.geometry_encoder is not None and geometry_path is not None:
        model.geometry_encoder.load_state_dict(load_encoder(recipe, geometry_path, "geometry").state_dict())
    spec = SampleSpec.from_recipe(recipe, reader.normalizer(recipe.model.action_scale, recipe.model.action_width))
    base = TrajectorySamples(reader, spec, seed=0)
    cached = with_frame_cache(base, model, recipe)
    if cached is base:
        return None
    out = {"workload": "loader_cost", "samples": min(samples, len(base))}
    for name, ds in (("frames", base), ("cached", cached)):
        ds[0]
        c = time.process_time()
        for i in range(out["samples"]):
            ds[i]
        out[f"{name}_ms_per_sample"] = round(1e3 * (time.process_time() - c) / out["samples"], 2)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recipe", default="cpu")
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--vae", type=Path, required=True)
    parser.add_argument("--geometry", type=Path, default=None)
    parser.add_argument("--clips", type=int, default=32)
    parser.add_argument("--episodes", type=int, default=4, help="episodes timed for the per-frame cost")
    parser.add_argument("--samples", type=int, default=48, help="samples timed for the loader (with a cache)")
    args = parser.parse_args()
    torch.set_grad_enabled(False)
    recipe = load_recipe(args.recipe)
    reader = DatasetReader(args.data, recipe)
    vae = load_encoder(recipe, args.vae, "vae")
    geometry = load_encoder(recipe, args.geometry, "geometry") if args.geometry else None
    print(json.dumps(vae_windows(recipe, reader, vae, args.clips)), flush=True)
    print(json.dumps(encode_cost(recipe, reader, vae, geometry, args.episodes)), flush=True)
    loader = loader_cost(recipe, reader, args.vae, args.geometry, args.samples)
    if loader is not None:
        print(json.dumps(loader), flush=True)


if __name__ == "__main__":
    main()
