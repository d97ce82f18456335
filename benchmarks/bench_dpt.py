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
over the ranks; and the trainer's resident state per rank (parameters, gradients, masks, Theta_0
anchors, optimiser state: local shards, counted tensor by tensor) for world 1 against world 2:

    python benchmarks/bench_dpt.py --fsdp-compare --steps 16 --threads 1       # step time, fsdp / ddp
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
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import torch
from torch import nn

from mergekit_dpt.dpt import DPTTrainer, StepInfo
from mergekit_dpt.optim import adam


class TinyLM(nn.Module):
    def __init__(self, vocab: int, d_model: int, layers: int, seq: int) -> None:
        super().__init__()
        self.embed = nn.Embedding(vocab, d_model)
        self.pos = nn.Parameter(torch.zeros(seq, d_model))
        layer = nn.TransformerEncoderLayer(d_model, max(1, d_model // 64), 4 * d_model, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.lm_head = nn.Linear(d_model, vocab)
        self.reg_head = nn.Linear(d_model, 1)

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.encoder(self.embed(tokens) + self.pos[: tokens.shape[1]])  # (B, T, D)


def lm_loss(model: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    tokens, _ = batch
    logits = model.lm_head(model(tokens[:, :-1]))  # (B, T-1, V)
    return nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]), tokens[:, 1:].reshape(-1))


def reg_loss(model: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    tokens, target = batch
    return nn.functional.mse_loss(model.reg_head(model(tokens[:, :-1])).squeeze(-1), target[:, :-1])


def make_batches(n: int, batch: int, seq: int, vocab: int, seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    gen = torch.Generator().manual_seed(seed)
    out = []
    for _ in range(n):
        tokens = torch.randint(0, vocab, (batch, seq + 1), generator=gen)
        out.append((tokens, (tokens.float() / vocab).cumsum(1) / torch.arange(1, seq + 2)))
    return out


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
    """Add the wall time of the trainer's DPT-specific calls (top-K selection, mask updates, gradient
    masking, restoring Theta_0) to ``work[0]``, wrapping instance attributes only; returns a counter of
    the selections that fell back to the radix path."""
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

    select = timed(trainer.allocator.select)

    def counted(*a: Any, **k: Any) -> Any:
        alloc = select(*a, **k)
        fallbacks[0] += not alloc.gathered
        return alloc

    trainer.allocator.select = counted  # type: ignore[method-assign]
    trainer.masks.add = timed(trainer.masks.add)  # type: ignore[method-assign]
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


# FSDP2 vs data parallel ------------------------------------------------------------------------------
def worker(args: argparse.Namespace) -> None:
    """One rank of a ``--worker`` run (under torchrun, or alone as a world of one); rank 0 prints JSON."""
    import torch.distributed as dist

    from mergekit_dpt.dpt import distributed as ddp
    from mergekit_dpt.dpt import init_from_env

    if args.threads:
        torch.set_num_threads(args.threads)
    if not init_from_env("gloo"):
        store = dist.FileStore(os.path.join(tempfile.mkdtemp(prefix="bench_dpt_"), "store"), 1)
        dist.init_process_group("gloo", store=store, rank=0, world_size=1)
    rank, world = dist.get_rank(), dist.get_world_size()
    torch.manual_seed(0)
    model = TinyLM(args.vocab, args.d_model, args.layers, args.seq)
    params = sum(p.numel() for p in model.parameters())
    local = args.batch // world
    batches = [(t[rank * local : (rank + 1) * local], y[rank * local : (rank + 1) * local])
               for t, y in make_batches(args.steps, args.batch, args.seq, args.vocab, seed=1)]
    share = 0.5 * max(1, args.steps // 2) / args.virtual_growth_steps
    trainer = DPTTrainer(model, {"lm": lm_loss, "reg": reg_loss}, scope=r"^(embed|pos|encoder)",
                         allocation={"lm": share, "reg": share}, lr=1e-4, progress=False, sharding=args.worker)
    del model  # the trainer keeps no reference to it: a user of a big model drops it here
    comm = [0.0]
    _time_collectives(trainer, ddp, comm)
    steps: list[float] = []
    last, rss = [time.perf_counter()], [0.0]

    def on_step(info: StepInfo) -> None:
        now = time.perf_counter()
        steps.append(now - last[0])
        last[0] = now
        rss[0] = _peak_rss_mib()  # before result() gathers

    built = _peak_rss_mib()
    result = trainer.fit(batches, epochs=1, on_step=on_step)
    after_result = _peak_rss_mib()
    with tempfile.TemporaryDirectory(prefix="bench_dpt_save_") as folder:
        result.save(folder)
        saved = _peak_rss_mib()
    report = {"rank": rank, "state_mib": _state_bytes(trainer) / 2**20, "peak_rss_built_mib": built,
              "peak_rss_training_mib": rss[0], "peak_rss_result_mib": after_result, "peak_rss_mib": saved,
              "median_step_s": statistics.median(steps[2:] or steps), "dpt_collectives_s": comm[0] / len(steps)}
    every = ddp.gather_objects(report)
    if rank == 0:
        print(json.dumps({"sharding": args.worker, "world": world, "threads": torch.get_num_threads(),
                          "params": params, "ranks": every}))
    dist.destroy_process_group()


def _peak_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _time_collectives(trainer: DPTTrainer, ddp: Any, total: list[float]) -> None:
    """Time DPT's own collectives: the gradient all-reduce (data parallel) or the selection (FSDP:
    histogram all-reduces and the local passes). FSDP's all-gathers and reduce-scatters happen inside
    forward and backward and are not separated."""
    def timed(fn: Callable[..., Any]) -> Callable[..., Any]:
        def wrapper(*a: Any, **k: Any) -> Any:
            start = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                total[0] += time.perf_counter() - start
        return wrapper

    ddp.average_gradients = timed(ddp.average_gradients)
    trainer.allocator.select = timed(trainer.allocator.select)  # type: ignore[method-assign]


def _state_bytes(trainer: DPTTrainer) -> int:
    """Resident trainer state on this rank: parameters, gradients, optimiser state (local shards),
    masks, the union of masks and the Theta_0 anchors."""
    from mergekit_dpt.dpt.sharding import local

    def nbytes(t: Any) -> int:
        return local(t).numel() * local(t).element_size() if isinstance(t, torch.Tensor) else 0

    size = sum(nbytes(a) for a in trainer.anchors.values()) + sum(nbytes(a) for a in trainer.masks.assigned.values())
    for task, c in trainer.copies.items():
        size += sum(nbytes(p) + nbytes(p.grad) for p in c.module.parameters())
        size += sum(nbytes(v) for state in c.optimizer.state.values() for v in state.values())
        size += sum(nbytes(m) for m in trainer.masks.masks[task].values())
    return size


def launch(args: argparse.Namespace, sharding: str, world: int) -> dict[str, Any]:
    flags = ["--worker", sharding, "--steps", str(args.steps), "--batch", str(args.batch), "--seq", str(args.seq),
             "--d-model", str(args.d_model), "--layers", str(args.layers), "--vocab", str(args.vocab),
             "--threads", str(args.threads), "--virtual-growth-steps", str(args.virtual_growth_steps)]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world}", __file__, *flags]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads or 1), "GLOO_SOCKET_IFNAME": "lo"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def fsdp_compare(args: argparse.Namespace, reps: int = 2) -> dict[str, Any]:
    """Step time of FSDP2 and data-parallel DPT, two processes each, runs interleaved."""
    runs: dict[str, list[dict[str, Any]]] = {"none": [], "fsdp": []}
    for _ in range(reps):
        for sharding in runs:
            runs[sharding].append(launch(args, sharding, 2))
    step = {s: statistics.median(r["ranks"][0]["median_step_s"] for r in rs) for s, rs in runs.items()}
    comm = {s: statistics.median(r["ranks"][0]["dpt_collectives_s"] for r in rs) for s, rs in runs.items()}
    return {"params": runs["none"][0]["params"], "global_batch": args.batch, "median_step_s": step,
            "dpt_collectives_s_per_step": comm, "ratio_fsdp_over_ddp": step["fsdp"] / step["none"], "runs": runs}


def fsdp_memory(args: argparse.Namespace) -> dict[str, Any]:
    """Resident trainer state per rank: world 1 (unsharded, and FSDP of one rank) against FSDP world 2."""
    one, fsdp1, fsdp2 = launch(args, "none", 1), launch(args, "fsdp", 1), launch(args, "fsdp", 2)
    per_rank = max(r["state_mib"] for r in fsdp2["ranks"])
    return {"params": one["params"], "state_mib_world1": one["ranks"][0]["state_mib"],
            "state_mib_fsdp_world1": fsdp1["ranks"][0]["state_mib"], "state_mib_fsdp_world2_per_rank": per_rank,
            "ratio_world2_over_world1": per_rank / one["ranks"][0]["state_mib"],
            "peak_rss_mib": {k: {"world1": one["ranks"][0][f"peak_rss_{k}mib"],
                                 "fsdp_world2": [r[f"peak_rss_{k}mib"] for r in fsdp2["ranks"]]}
                             for k in ("built_", "training_", "result_", "")},
            "ratio_peak_rss_training": max(r["peak_rss_training_mib"] for r in fsdp2["ranks"])
            / one["ranks"][0]["peak_rss_training_mib"],
            "ratio_peak_rss_after_save": max(r["peak_rss_mib"] for r in fsdp2["ranks"])
            / one["ranks"][0]["peak_rss_mib"]}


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
    parser.add_argument("--worker", choices=("none", "fsdp"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        worker(args)
        return 0
    result = fsdp_compare(args) if args.fsdp_compare else fsdp_memory(args) if args.fsdp_memory else run(args)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            fh.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
