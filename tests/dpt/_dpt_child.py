"""A DPT run in its own process, for the SIGKILL-resume and the 2-process (torchrun, gloo) tests.

    python _dpt_child.py OUT --state STATE [--kill-at N]      # single process, optional self-SIGKILL
    python -m torch.distributed.run --standalone --nproc_per_node=2 _dpt_child.py OUT --ddp

Deterministic: the model, data and DPT options are fixed; dropout and DataLoader shuffling draw from
the global RNG, so resuming must restore it (the 2-process run has no dropout: each rank would draw
its own masks). Under ``--ddp`` each rank gets one half of every global
batch; the single-process reference (``run_reference``) feeds both halves as two chunks of one
batch, so the gradient is the same mean of the two halves' mean gradients, bit for bit.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from typing import Any

import torch

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mergekit_dpt.dpt import DPTResult, DPTTrainer, StepInfo, init_from_env  # noqa: E402
from tests.dpt.dpthelpers import TinyNet, dataset, loss_a, loss_b  # noqa: E402

EPOCHS = 3
BATCH = 8


def chunked(loss: Any) -> Any:
    """A loss over a list of chunks: the mean of the chunks' mean losses."""

    def fn(model: torch.nn.Module, chunks: list[Any]) -> torch.Tensor:
        return sum((loss(model, c) for c in chunks), torch.zeros(())) / len(chunks)

    fn.__name__ = loss.__name__
    return fn


def trainer(dropout: float = 0.2) -> DPTTrainer:
    tasks = {"a": chunked(loss_a), "b": chunked(loss_b)}
    return DPTTrainer(TinyNet(dropout=dropout), tasks, scope=r"^trunk\.", allocation={"a": 0.4, "b": 0.4},
                      growth_fraction=0.5, lr={"a": 0.01, "b": 0.005}, progress=False)


def shuffled_loaders() -> dict[str, torch.utils.data.DataLoader]:
    """Per-task loaders that shuffle with the global RNG (what resuming must replay)."""
    def collate(items: list[tuple[torch.Tensor, torch.Tensor]]) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(torch.stack([i[0] for i in items]), torch.stack([i[1] for i in items]))]

    return {t: torch.utils.data.DataLoader(dataset(40, seed=s), batch_size=BATCH, shuffle=True, collate_fn=collate)
            for t, s in (("a", 1), ("b", 2))}


def global_batches(rank: int | None) -> list[list[tuple[torch.Tensor, torch.Tensor]]]:
    """Fixed global batches of 2 x 4 rows: both halves as chunks (rank None) or rank's half."""
    data = dataset(48, seed=3).tensors
    out = []
    for start in range(0, 48, 8):
        rows = [slice(start + 4 * h, start + 4 * h + 4) for h in (0, 1)]
        halves = [(data[0][r], data[1][r]) for r in rows]
        out.append(halves if rank is None else [halves[rank]])
    return out


def run_resumable(out: Path, state: Path, kill_at: int | None) -> DPTResult:
    def on_step(info: StepInfo) -> None:
        if kill_at is not None and info.step == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

    result = trainer().fit(shuffled_loaders(), epochs=EPOCHS, state_path=state, state_every=3, on_step=on_step)
    result.save(out)
    return result


def run_reference() -> DPTResult:
    """The single-process run the 2-process run must reproduce."""
    return trainer(dropout=0.0).fit(global_batches(None), epochs=EPOCHS)


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--state", type=Path)
    parser.add_argument("--kill-at", type=int)
    parser.add_argument("--ddp", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.ddp:
        init_from_env("gloo")
        rank = torch.distributed.get_rank()
        trainer(dropout=0.0).fit(global_batches(rank), epochs=EPOCHS).save(args.out)
        torch.distributed.destroy_process_group()
        return 0
    run_resumable(args.out, args.state, args.kill_at)
    return 0


if __name__ == "__main__":
    sys.exit(main())
