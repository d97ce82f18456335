"""FSDP2 against data-parallel DPT and the trainer's state per rank (``bench_dpt.py --fsdp-compare`` /
``--fsdp-memory``; see that script's docstring). Each torchrun rank runs ``bench_dpt.py --worker ...``."""

from __future__ import annotations

import argparse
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
from _bench_dpt_models import TinyLM, lm_loss, make_batches, reg_loss

from mergekit_dpt.dpt import DPTTrainer, StepInfo

BENCH = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bench_dpt.py")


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
    trainer.allocator.select_all = timed(trainer.allocator.select_all)  # type: ignore[method-assign]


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
             "--threads", str(args.threads), "--virtual-growth-steps", str(args.virtual_growth_steps),
             *(["--keep-unsharded"] if args.keep_unsharded else [])]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={world}", BENCH, *flags]
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads or 1), "GLOO_SOCKET_IFNAME": "lo"}
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{proc.stderr[-4000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def fsdp_compare(args: argparse.Namespace, reps: int = 2) -> dict[str, Any]:
    """Step time of FSDP2 and data-parallel DPT in ONE ``torchrun`` launch of two processes: both
    trainers (same model, same global batches) are built side by side and their steps interleaved
    (none, fsdp, fsdp, none, ...), so both see the same machine load; ``reps`` launches."""
    runs = [launch(args, "compare", 2) for _ in range(reps)]
    ratio = statistics.median(r["ranks"][0]["paired_ratio"] for r in runs)
    step = {s: statistics.median(r["ranks"][0]["median_step_s"][s] for r in runs) for s in ("none", "fsdp")}
    comm = {s: statistics.median(r["ranks"][0]["selection_s"][s] for r in runs) for s in ("none", "fsdp")}
    return {"params": runs[0]["params"], "global_batch": args.batch, "median_step_s": step,
            "selection_s_per_growth_step": comm, "ratio_fsdp_over_ddp": ratio,
            "fsdp_communication_share": statistics.median(r["ranks"][0]["fsdp_comm_share"] for r in runs),
            "load_average": os.getloadavg(), "runs": runs}


def compare_worker(args: argparse.Namespace) -> None:
    """One rank of ``--worker compare``: a data-parallel and an FSDP2 trainer, steps interleaved."""
    import torch.distributed as dist

    from mergekit_dpt.dpt import distributed as ddp
    from mergekit_dpt.dpt import init_from_env
    from mergekit_dpt.dpt.sharding import FSDP

    if args.threads:
        torch.set_num_threads(args.threads)
    init_from_env("gloo")
    rank, world = dist.get_rank(), dist.get_world_size()
    local = args.batch // world
    batches = [(t[rank * local : (rank + 1) * local], y[rank * local : (rank + 1) * local])
               for t, y in make_batches(args.steps, args.batch, args.seq, args.vocab, seed=1)]
    share = 0.5 * max(1, args.steps // 2) / args.virtual_growth_steps
    modes = {"none": "none", "fsdp": FSDP(reshard_after_forward=not args.keep_unsharded)}
    trainers, selection = {}, {m: [0.0] * args.steps for m in modes}
    for mode, sharding in modes.items():
        torch.manual_seed(0)
        model = TinyLM(args.vocab, args.d_model, args.layers, args.seq)
        params = sum(p.numel() for p in model.parameters())
        trainer = DPTTrainer(model, {"lm": lm_loss, "reg": reg_loss}, scope=r"^(embed|pos|encoder)",
                             allocation={"lm": share, "reg": share}, lr=1e-4, progress=False, sharding=sharding)
        trainer._start(batches, 1, None, None)  # what fit() does before its first step
        _time_selection(trainer, selection[mode])
        trainers[mode] = trainer
    times: dict[str, list[float]] = {m: [] for m in modes}
    comm_share = []
    for i in range(args.steps):
        for mode in (modes if i % 2 == 0 else list(modes)[::-1]):
            dist.barrier()
            profiled = mode == "fsdp" and args.steps >= 8 and i >= args.steps - 2  # two frozen-phase steps
            start = time.perf_counter()
            with _FSDPProfile(profiled) as comm:
                trainers[mode]._train_step(trainers[mode].batches.next())
            if profiled:  # the profiler slows the step down: a share, not a step time
                comm_share.append(comm[0] / (time.perf_counter() - start))
            else:
                times[mode].append(time.perf_counter() - start)
    skip = 2
    report = {"rank": rank, "median_step_s": {m: statistics.median(t[skip:]) for m, t in times.items()},
              "paired_ratio": statistics.median(f / n for f, n in zip(times["fsdp"][skip:], times["none"][skip:])),
              "steps_s": times,
              "selection_s": {m: statistics.median(v[skip : args.steps // 2] or v) for m, v in selection.items()},
              "fsdp_comm_share": statistics.median(comm_share) if comm_share else None}
    every = ddp.gather_objects(report)
    if rank == 0:
        print(json.dumps({"sharding": "compare", "world": world, "threads": torch.get_num_threads(),
                          "params": params, "ranks": every}))
    dist.destroy_process_group()


def _time_selection(trainer: DPTTrainer, per_step: list[float]) -> None:
    """Add the wall time of the trainer's top-K selections (a step's batch of requests, the masks'
    update included) to ``per_step[trainer.step]``."""
    select_all = trainer.allocator.select_all

    def timed(*a: Any, **k: Any) -> Any:
        start = time.perf_counter()
        try:
            return select_all(*a, **k)
        finally:
            per_step[trainer.step] += time.perf_counter() - start

    trainer.allocator.select_all = timed  # type: ignore[method-assign]


class _FSDPProfile:
    """With ``on``: torch.profiler over the block; ``[seconds]`` spent inside FSDP2's all-gather and
    reduce-scatter ranges (their copies into and out of the flat buffers included)."""

    def __init__(self, on: bool) -> None:
        self.on, self.seconds = on, [0.0]
        self.prof: Any = None

    def __enter__(self) -> list[float]:
        if self.on:
            from torch.profiler import ProfilerActivity, profile

            self.prof = profile(activities=[ProfilerActivity.CPU])
            self.prof.__enter__()
        return self.seconds

    def __exit__(self, *exc: Any) -> None:
        if self.prof is None:
            return
        self.prof.__exit__(*exc)
        comm = ("FSDP::all_gather", "FSDP::post_backward_reduce")
        self.seconds[0] = sum(e.cpu_time_total for e in self.prof.key_averages()
                              if e.key.startswith(comm)) / 1e6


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
