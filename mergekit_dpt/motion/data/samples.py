"""Samples as arrays, batches as tensors, and the window rule every data source shares.

A sample is one ego (slot 0) and up to N neighbours (slots 1..N, nearest first unless a data
protocol orders them otherwise, padding last) over ``obs_len + fut_len`` steps, in metres, centred on
the ego's last observed position.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from mergekit_dpt.errors import DataError

OBS_LEN, FUT_LEN = 9, 12
SEQ_LEN = OBS_LEN + FUT_LEN


@dataclass(frozen=True)
class MotionSamples:
    traj: np.ndarray  # (S, A, T, 2) float32, ego-centred metres, 0 where invalid
    valid: np.ndarray  # (S, A, T) bool; the model takes slot a as a real agent iff valid[:, a, obs_len - 1]
    origin: np.ndarray  # (S, 2) float64 world position of the ego at the last observed step
    meta: np.ndarray  # (S, 3) int64: scene index, first frame (or step), ego id
    cues: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (S, A, To, ..., c) float32
    cue_valid: dict[str, np.ndarray] = field(default_factory=dict)  # name -> (S, A, To[, J]) bool
    notes: dict[str, int] = field(default_factory=dict)  # what the build left out: reason -> count (see LEFT_OUT)

    def __len__(self) -> int:
        return int(self.traj.shape[0])

    @property
    def n_agents(self) -> int:
        return int(self.traj.shape[1])

    def subset(self, index: np.ndarray) -> MotionSamples:
        return MotionSamples(
            self.traj[index],
            self.valid[index],
            self.origin[index],
            self.meta[index],
            {k: v[index] for k, v in self.cues.items()},
            {k: v[index] for k, v in self.cue_valid.items()},
            dict(self.notes),
        )

    def save(self, path: Path) -> None:
        arrays = {"traj": self.traj, "valid": self.valid, "origin": self.origin, "meta": self.meta}
        arrays |= {f"cue.{k}": v for k, v in self.cues.items()}
        arrays |= {f"cue_valid.{k}": v for k, v in self.cue_valid.items()}
        arrays |= {f"note.{k}": np.int64(v) for k, v in self.notes.items()}
        np.savez(path, **arrays)  # type: ignore[arg-type]

    @classmethod
    def load(cls, path: Path) -> MotionSamples:
        with np.load(path) as z:
            cues = {k[4:]: z[k] for k in z.files if k.startswith("cue.")}
            cue_valid = {k[10:]: z[k] for k in z.files if k.startswith("cue_valid.")}
            notes = {k[5:]: int(z[k]) for k in z.files if k.startswith("note.")}
            return cls(z["traj"], z["valid"], z["origin"], z["meta"], cues, cue_valid, notes)


def concat(parts: list[MotionSamples]) -> MotionSamples:
    """Samples of several scenes in one set (slots padded to the widest)."""
    if not parts:
        raise DataError("no samples to concatenate")
    A = max(p.n_agents for p in parts)
    parts = [pad_agents(p, A) for p in parts]
    names = sorted(parts[0].cues)
    return MotionSamples(
        np.concatenate([p.traj for p in parts]),
        np.concatenate([p.valid for p in parts]),
        np.concatenate([p.origin for p in parts]),
        np.concatenate([p.meta for p in parts]),
        {k: np.concatenate([p.cues[k] for p in parts]) for k in names},
        {k: np.concatenate([p.cue_valid[k] for p in parts]) for k in names},
        add_notes(*(p.notes for p in parts)),
    )


def add_notes(*notes: dict[str, int]) -> dict[str, int]:
    """The counts of several builds added up (reasons with a zero count are dropped)."""
    out: dict[str, int] = {}
    for n in notes:
        for k, v in n.items():
            out[k] = out.get(k, 0) + v
    return {k: v for k, v in out.items() if v}


def pad_agents(s: MotionSamples, n_agents: int) -> MotionSamples:
    extra = n_agents - s.n_agents
    if extra <= 0:
        return s

    def pad(a: np.ndarray) -> np.ndarray:
        return np.pad(a, [(0, 0), (0, extra)] + [(0, 0)] * (a.ndim - 2))

    return replace(
        s,
        traj=pad(s.traj),
        valid=pad(s.valid),
        cues={k: pad(v) for k, v in s.cues.items()},
        cue_valid={k: pad(v) for k, v in s.cue_valid.items()},
    )


def select_neighbours(
    window: np.ndarray, ego: int, radius: float = 6.0, max_neighbours: int = 16, obs_len: int = OBS_LEN
) -> np.ndarray:
    """Indices (ego first) of the agents of one sample, from ``window`` (T, M, 2) with NaN = absent.

    Neighbours are present at every observed step, come within ``radius`` of the ego at some
    observed step (the future is never looked at), and the ``max_neighbours`` nearest at the last
    observed step are kept, nearest first.
    """
    obs = window[:obs_len]  # (To, M, 2)
    present = ~np.isnan(obs).any(axis=(0, 2))  # (M,)
    dist = np.linalg.norm(obs - obs[:, ego : ego + 1], axis=-1)  # (To, M)
    close = np.nan_to_num(dist, nan=np.inf).min(axis=0) < radius
    cand = np.flatnonzero(present & close)
    cand = cand[cand != ego]
    order = np.argsort(dist[-1, cand], kind="stable")[:max_neighbours]
    return np.concatenate([[ego], cand[order]]).astype(np.int64)


def centre(
    window: np.ndarray, agents: np.ndarray, n_agents: int, obs_len: int = OBS_LEN
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(traj (A, T, 2) float32, valid (A, T) bool, origin (2,)) of one sample, padded to n_agents."""
    sel = window[:, agents]  # (T, k, 2)
    origin = sel[obs_len - 1, 0].astype(np.float64)
    valid = ~np.isnan(sel).any(axis=-1)  # (T, k)
    traj = np.where(valid[..., None], sel - origin, 0.0).astype(np.float32)
    T, k = valid.shape
    out_t = np.zeros((n_agents, T, 2), np.float32)
    out_v = np.zeros((n_agents, T), bool)
    out_t[:k], out_v[:k] = traj.transpose(1, 0, 2), valid.T
    return out_t, out_v, origin


@dataclass
class MotionBatch:
    traj: Tensor  # (B, A, T, 2) float32
    valid: Tensor  # (B, A, T) bool
    cues: dict[str, Tensor] = field(default_factory=dict)  # name -> (B, A, To, ..., c)
    cue_valid: dict[str, Tensor] = field(default_factory=dict)  # name -> (B, A, To[, J]) bool

    @property
    def agent_ok(self) -> Tensor:  # (B, A) real agents
        return self.valid[:, :, OBS_LEN - 1]

    def future(self, obs_len: int = OBS_LEN) -> tuple[Tensor, Tensor, Tensor]:
        """(ego future (B, F, 2), neighbour futures (B, A-1, F, 2), their validity (B, A-1, F))."""
        return self.traj[:, 0, obs_len:], self.traj[:, 1:, obs_len:], self.valid[:, 1:, obs_len:]

    def to(self, device: torch.device | str) -> MotionBatch:
        return MotionBatch(
            self.traj.to(device),
            self.valid.to(device),
            {k: v.to(device) for k, v in self.cues.items()},
            {k: v.to(device) for k, v in self.cue_valid.items()},
        )

    def __len__(self) -> int:
        return int(self.traj.shape[0])


ROTATED_CUES = ("pose3d",)  # cues whose first two components are ground-plane (x, y) vectors, like the trajectory
# box3d (h, w, l, yaw) is a displacement from the agent's own last observed box: a rotation adds the same angle
# to every yaw, which leaves it unchanged. 2D image cues (box2d, pose2d, in pixels) are never rotated.


def rotate(points: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Rotate every sample's (x, y) vectors (S, ..., 2) about the origin by its angle (S,)."""
    c, s = np.cos(angles), np.sin(angles)
    rot = np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2).astype(np.float32)  # (S, 2, 2)
    return np.einsum("sij,s...j->s...i", rot, points)


def rotate_cue(values: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """A cue (S, A, To, ..., c >= 2) with its (x, y) components rotated by each sample's angle; the rest kept."""
    out = values.astype(np.float32, copy=True)
    out[..., :2] = rotate(values[..., :2], angles)
    return out


def occupied_slots(valid: np.ndarray) -> np.ndarray:
    """Per sample (S,), 1 + the last slot holding an agent at some step of ``valid`` (S, A, T); 0 if none."""
    occupied: np.ndarray = np.any(valid, axis=2)  # (S, A)
    last = occupied.shape[1] - np.argmax(occupied[:, ::-1], axis=1)  # (S,)
    return np.where(np.any(occupied, axis=1), last, 0)


class MotionLoader:
    """Batches of samples; shuffling and rotation augmentation are drawn from (seed, epoch).

    Padding slots are trimmed to the widest sample of each batch. ``set_epoch`` changes the order.
    Rotation turns the trajectories and the ground-plane part of every cue in ``ROTATED_CUES`` by the
    same angle per sample, so the geometry of an agent's cues relative to its path is unchanged.
    """

    def __init__(
        self,
        samples: MotionSamples,
        batch_size: int = 64,
        *,
        shuffle: bool = False,
        rotate: bool = False,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> None:
        if batch_size < 1:
            raise DataError(f"batch size must be positive, got {batch_size}")
        self.samples, self.batch_size = samples, batch_size
        self.shuffle, self.rotate, self.seed, self.device = shuffle, rotate, seed, device
        self.epoch = 0
        self._n_agents = occupied_slots(samples.valid)  # (S,)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return -(-len(self.samples) // self.batch_size)

    def __iter__(self) -> Iterator[MotionBatch]:
        rng = np.random.default_rng([self.seed, self.epoch])
        S = len(self.samples)
        order = rng.permutation(S) if self.shuffle else np.arange(S)
        angles = rng.uniform(0.0, 2 * np.pi, S) if self.rotate else None
        for start in range(0, S, self.batch_size):
            idx = order[start : start + self.batch_size]
            yield self.collate(idx, None if angles is None else angles[idx])

    def collate(self, idx: np.ndarray, angles: np.ndarray | None = None) -> MotionBatch:
        s = self.samples
        A = max(int(self._n_agents[idx].max()), 1)
        traj = s.traj[idx, :A]
        cues = {k: v[idx, :A] for k, v in s.cues.items()}
        if angles is not None:
            traj = rotate(traj, angles) * s.valid[idx, :A, :, None]
            cues |= {k: rotate_cue(v, angles) for k, v in cues.items() if k in ROTATED_CUES}
        batch = MotionBatch(
            torch.from_numpy(np.ascontiguousarray(traj, dtype=np.float32)),
            torch.from_numpy(np.ascontiguousarray(s.valid[idx, :A])),
            {k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in cues.items()},
            {k: torch.from_numpy(np.ascontiguousarray(v[idx, :A])) for k, v in s.cue_valid.items()},
        )
        return batch.to(self.device)
