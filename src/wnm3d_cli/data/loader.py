"""Training samples of paper Sec. 3.1 / Appendix A: history, current frame, 32-step future and actions.

For a trajectory and a replanning time t: K history frames evenly spaced over the inclusive
interval [I_0, I_t] (the last one is I_t), the current frame I_t, the next 32 frames and the 32
actions in the local frame of the pose at t. Past the end of the trajectory the future holds the
final frame and the actions are zero motion, so the policy learns to stop. The time t is drawn
uniformly per (seed, epoch, episode), which makes an epoch reproducible and worker-independent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.utils.data import Dataset

from ..sim.geometry import local_increments
from .normalize import ActionNormalizer
from .reader import DatasetReader


def history_indices(t: int, k: int) -> np.ndarray:
    """K frame indices evenly spaced over the inclusive [0, t] (repeats when t + 1 < K); last is t."""
    return np.round(np.linspace(0.0, float(t), k)).astype(np.int64)


def future_indices(t: int, horizon: int, num_frames: int) -> np.ndarray:
    return np.minimum(np.arange(t + 1, t + 1 + horizon), num_frames - 1)


@dataclass(frozen=True)
class SampleSpec:
    history: int  # K
    horizon: int  # B * N_a = B * N_v
    normalizer: ActionNormalizer


def build_sample(poses: np.ndarray, t: int, spec: SampleSpec) -> dict[str, np.ndarray]:
    """Frame indices and action targets for replanning time `t` of a trajectory with these poses."""
    n = len(poses)
    if not 0 <= t < n:
        raise IndexError(f"replanning time {t} outside a trajectory of {n} frames")
    actions = local_increments(poses, t, spec.horizon)
    return {
        "history_index": history_indices(t, spec.history),
        "current_index": np.int64(t),
        "future_index": future_indices(t, spec.horizon, n),
        "actions_raw": actions.astype(np.float32),
        "actions": spec.normalizer.normalize(actions),
        "action_mask": spec.normalizer.mask(),
    }


def sample_time(seed: int, epoch: int, episode_index: int, num_frames: int) -> int:
    rng = np.random.default_rng([seed, epoch, episode_index])
    return int(rng.integers(0, num_frames))


class TrajectorySamples(Dataset):
    """One sample per trajectory per epoch, at a replanning time drawn from (seed, epoch, episode).

    Worker-safe: everything a worker needs is read lazily and deterministically from the folder.
    """

    def __init__(self, reader: DatasetReader, spec: SampleSpec, seed: int):
        self.reader = reader
        self.spec = spec
        self.seed = seed
        self.epoch = 0
        self.episode_ids = reader.episode_indices()
        self.num_frames = reader.episodes.column("num_frames").to_pylist()
        self.instructions = reader.episodes.column("instruction").to_pylist()

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return len(self.episode_ids)

    def __getitem__(self, i: int) -> dict:
        episode = self.episode_ids[i]
        t = sample_time(self.seed, self.epoch, episode, self.num_frames[i])
        return self.sample_at(i, t)

    def sample_at(self, i: int, t: int) -> dict:
        episode = self.episode_ids[i]
        poses = self.reader.poses(episode)
        s = build_sample(poses, t, self.spec)
        wanted = np.concatenate([s["history_index"], [s["current_index"]], s["future_index"]])
        frames = self.reader.rgb(episode, wanted)
        k = self.spec.history
        return {
            "history": torch.from_numpy(np.ascontiguousarray(frames[:k])),
            "current": torch.from_numpy(np.ascontiguousarray(frames[k])),
            "future": torch.from_numpy(np.ascontiguousarray(frames[k + 1 :])),
            "actions": torch.from_numpy(s["actions"]),
            "actions_raw": torch.from_numpy(s["actions_raw"]),
            "action_mask": torch.from_numpy(s["action_mask"]),
            "instruction": self.instructions[i],
            "episode_index": episode,
            "t": t,
        }
