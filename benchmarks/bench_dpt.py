"""Per-step overhead of DPT versus plain fine-tuning of the same task copies (CPU).

A small transformer (token embedding, ``--layers`` encoder layers of width ``--d-model``, two task
heads: next-token classification and a per-token regression) is trained with :class:`DPTTrainer`
(scope: embedding + encoder, allocation 50:50, growth 1:1, Adam) for ``--steps`` steps. After every
DPT step, the benchmark runs one plain step of two independent copies of the same model (zero_grad,
loss, backward, the same (fused) Adam step on every parameter, i.e. full masks) on the same batches, so both see the
same machine load (the two alternate: DPT, plain, DPT, plain, ...). Reported per phase (growth,
frozen): the median over steps of the paired ratio DPT step / adjacent plain step (robust to a busy
machine), the median extra milliseconds, and the time DPT spent in its own work (top-K selection,
mask updates, gradient masking, restoring Theta_0 outside the masks), measured by timing those calls
on the trainer's own objects; plus the whole-run ratio of total times and how many selections fell
back from the hinted gather to the radix selection.

A real run grows masks over thousands of steps (the paper: 50 epochs), so each step allocates a small
K (about 1.6k coordinates here for 1000 growth steps). A benchmark of ``--steps`` steps reproduces that
per-step K by scaling each task's allocation share to ``0.5 * growth_steps / --virtual-growth-steps``
(default 1000). ``--stress`` keeps the 50:50 allocation instead, so the short run allocates
``0.5 * scope / growth_steps`` coordinates per step (tens of thousands): the worst case for the
selection.

    python benchmarks/bench_dpt.py                      # defaults: d_model 256, 4 layers, batch 32 x 32
    python benchmarks/bench_dpt.py --steps 40 --json out.json

The per-step DPT overhead in milliseconds does not depend on the batch (it is a handful of
elementwise passes over the scope plus the top-K gather), so the ratio falls as batches grow.

Recorded (torch 2.13 CPU, 2-core Xeon VM shared with other jobs, load ~3.3; ``--threads 1``;
3,430,145 parameters, scope 3,298,304 coordinates, K = 1,649 per task-step; medians of paired steps):

    python benchmarks/bench_dpt.py --threads 1              # 60 steps, batch 32 x 32 tokens
    growth: DPT 0.727 s, plain 0.656 s per step (2 tasks) -> 1.09x; DPT's own work 71 ms
    frozen: DPT 0.721 s, plain 0.644 s                     -> 1.07x; DPT's own work 38 ms
    whole run (warm-up included)                            -> 1.11x
    python benchmarks/bench_dpt.py --threads 1 --stress --steps 40   # K = 82,457 per task-step
    growth 1.27x, frozen 1.05x, whole run 1.17x

After Algorithm 1 moved into ``dpt_step`` (same machine, load 2.5-4.3, two runs each, before / after
interleaved): growth 1.13x, 1.08x before / 1.09x, 1.07x after; frozen 1.04x, 1.04x / 1.01x, 1.04x;
whole run 1.08x, 1.07x / 1.06x, 1.07x.

With two threads on that oversubscribed machine every parallel kernel waits for a descheduled thread
(a plain step took 4.4 s instead of 0.66 s), so thread-count comparisons need a quiet machine.

FSDP2 (``sharding="fsdp"``) against data parallel, two CPU processes (gloo), one global batch split
over the ranks (``--fsdp-compare``: both trainers built in one launch, their steps interleaved, the
median of the paired step ratios, FSDP2's communication share from torch.profiler over two steps;
``--keep-unsharded`` for ``FSDP(reshard_after_forward=False)``); and the trainer's resident state
per rank (parameters, gradients, masks, Theta_0
anchors, optimiser state: local shards, counted tensor by tensor) for world 1 against world 2:

    python benchmarks/bench_dpt.py --fsdp-compare --steps 16 --threads 1       # step time, fsdp / ddp, 2 launches
    MALLOC_MMAP_THRESHOLD_=65536 python benchmarks/bench_dpt.py --fsdp-memory --d-model 512 --layers 16 \
        --steps 4 --batch 4 --seq 16 --threads 1                                 # 51M parameters

The peak RSS it also reports is the whole process's (the user's model and the CPU snapshot of Theta_0
are replicated on every rank). Without ``MALLOC_MMAP_THRESHOLD_`` glibc raises its mmap threshold as
FSDP frees its per-block buffers and then keeps the freed heap pages, so the RSS of FSDP ranks shows
heap retention (about 1 GiB here), not live memory; the fixed threshold returns them.
"""

from __future__ import annotations

import argparse
import copy
import functools
import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import torch
from _bench_dpt_models import TinyLM, lm_loss, make_batches, reg_loss
from torch import nn

from mergekit_dpt.dpt import DPTTrainer, StepInfo
from mergekit_dpt.optim import adam


def run(args: argparse.Namespace) -> dict[str, Any]:
    torch.manual_seed(0)
    if args.threads:
        torch.set_num_threads(args.threads)
    model = TinyLM(args.vocab, args.d_model, args.layers, args.seq)
    tasks = {"lm": lm_loss, "reg": reg_loss}
    batches = make_batches(args.steps, args.batch, args.seq, args.vocab, seed=1)
    plain = {t: copy.deepcopy(model) for t in tasks}
    plain_opt = {t: adam(list(m.parameters()), 1e-4) for t, m in plain.items()}  # DPT's default optimiser
    growth = max(1, args.steps // 2)
    share = 0.5 if args.stress else 0.5 * growth / args.virtual_growth_steps
    trainer = DPTTrainer(model, tasks, scope=r"^(embed|pos|encoder)", allocation={"lm": share, "reg": share},
                         lr=1e-4, progress=False)
    times: dict[str, list[float]] = {"growth": [], "frozen": [], "plain": [], "work": []}
    work = [0.0]  # seconds in DPT's own calls during the current step
    fallbacks = _time_calls(trainer, work)
    last = [0.0]

    def plain_step(index: int) -> float:
        start = time.perf_counter()
        for task, loss_fn in tasks.items():
            plain_opt[task].zero_grad(set_to_none=True)
            loss_fn(plain[task], batches[index]).backward()
            plain_opt[task].step()
        return time.perf_counter() - start

    def on_step(info: StepInfo) -> None:
        times[info.phase].append(time.perf_counter() - last[0])
        times["work"].append(work[0])
        times["plain"].append(plain_step(info.step - 1))
        work[0] = 0.0
        last[0] = time.perf_counter()

    last[0] = time.perf_counter()
    trainer.fit(batches, epochs=1, on_step=on_step)
    return summarise(args, model, trainer, times, fallbacks[0])


def _time_calls(trainer: DPTTrainer, work: list[float]) -> list[int]:
    """Add the wall time of the trainer's DPT-specific calls (a step's top-K selection with its mask
    updates and optimiser resets, gradient masking, restoring Theta_0) to ``work[0]``, wrapping
    instance attributes only; returns a counter of the selections that fell back to the radix path."""
    fallbacks = [0]

    def timed(fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def wrapper(*a: Any, **k: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                work[0] += time.perf_counter() - start
        return wrapper

    select = trainer.allocator.select

    def counted(*a: Any, **k: Any) -> Any:  # a request asked alone (the batch's fallback, the CPU path)
        alloc = select(*a, **k)
        fallbacks[0] += not alloc.gathered
        return alloc

    trainer.allocator.select = counted  # type: ignore[method-assign]
    trainer.allocator.select_all = timed(trainer.allocator.select_all)  # type: ignore[method-assign]  # + masks.add
    for c in trainer.copies.values():
        c.masked.mask_gradients = timed(c.masked.mask_gradients)  # type: ignore[method-assign]
        c.masked.restore = timed(c.masked.restore)  # type: ignore[method-assign]
    return fallbacks


def _phase(times: dict[str, list[float]], phase: str, skip: int) -> dict[str, float]:
    offset = 0 if phase == "growth" else len(times["growth"])
    dpt = times[phase][skip:]
    plain = times["plain"][offset + skip : offset + skip + len(dpt)]
    work = times["work"][offset + skip : offset + skip + len(dpt)]
    return {
        "median_dpt_s": statistics.median(dpt),
        "median_plain_s": statistics.median(plain),
        "ratio": statistics.median(d / p for d, p in zip(dpt, plain)),
        "extra_ms": 1e3 * statistics.median(d - p for d, p in zip(dpt, plain)),
        "dpt_work_ms": 1e3 * statistics.median(work),
    }


def summarise(
    args: argparse.Namespace, model: nn.Module, trainer: DPTTrainer, times: dict[str, list[float]], fallbacks: int
) -> dict[str, Any]:
    skip = 2  # warm-up steps of each phase (first-touch allocations, the first radix selection)
    total_dpt = sum(times["growth"]) + sum(times["frozen"])
    return {
        "config": {k: getattr(args, k) for k in ("d_model", "layers", "batch", "seq", "vocab", "steps",
                                                 "virtual_growth_steps", "stress")},
        "threads": torch.get_num_threads(),
        "params": sum(p.numel() for p in model.parameters()),
        "scope_size": trainer.masks.scope_size,
        "growth_steps": trainer.schedule.growth_steps if trainer.schedule else None,
        "k_per_step": {t: trainer.schedule.quota(t, 0) for t in trainer.cfg.tasks} if trainer.schedule else None,
        "radix_fallbacks": fallbacks,
        "growth": _phase(times, "growth", skip),
        "frozen": _phase(times, "frozen", skip),
        "ratio_run": total_dpt / sum(times["plain"]),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--d-model", type=int, default=256)
    parser.add_argument("--layers", type=int, default=4)
    parser.add_argument("--batch", type=int, default=32)
    parser.add_argument("--seq", type=int, default=32)
    parser.add_argument("--vocab", type=int, default=512)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--virtual-growth-steps", type=int, default=1000,
                        help="size the per-step K as for a run growing masks over this many steps")
    parser.add_argument("--stress", action="store_true", help="50:50 allocation within --steps (huge K per step)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--json", default=None, help="also write the result to this file")
    parser.add_argument("--fsdp-compare", action="store_true", help="FSDP2 vs data-parallel step, 2 processes")
    parser.add_argument("--fsdp-memory", action="store_true", help="trainer state per rank, world 1 vs 2")
    parser.add_argument("--keep-unsharded", action="store_true",
                        help="--fsdp-compare with FSDP(reshard_after_forward=False)")
    parser.add_argument("--worker", choices=("none", "fsdp", "compare"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker or args.fsdp_compare or args.fsdp_memory:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        import bench_dpt_fsdp as fsdp
    if args.worker:
        (fsdp.compare_worker if args.worker == "compare" else fsdp.worker)(args)
        return 0
    result = fsdp.fsdp_compare(args) if args.fsdp_compare else fsdp.fsdp_memory(args) if args.fsdp_memory else run(args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
