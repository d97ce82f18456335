"""Benchmarks of the reference motion model: simulator throughput, training throughput, batch-1
latency, parameter counts and FLOPs.

    python benchmarks/bench_motion.py [--threads 1] [--quick] [--json out.json]

Training throughput is measured for joint pretraining (a planner step and a forecaster step per
batch, i.e. two forward + backward passes) and for single-task fine-tuning (one), on simulator
batches of 64 samples with 17 agents (ego + 16 neighbours). FLOPs are counted by
``torch.utils.flop_counter`` (a multiply-add = 2 FLOPs) for one sample of 17 agents.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from typing import Any

import torch
from torch.utils.flop_counter import FlopCounterMode

from mergekit_dpt.motion import CrowdSimConfig, MotionLoader, UnifiedMotionModel, preset, simulate_samples
from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.train import finetune_steps, pretrain_steps


def simulator_throughput(n: int) -> dict[str, float]:
    start = time.perf_counter()
    samples = simulate_samples(n, seed=0)
    seconds = time.perf_counter() - start
    return {"samples": len(samples), "seconds": seconds, "samples_per_s": len(samples) / seconds}


def full_batch(batch_size: int, seed: int = 0) -> MotionBatch:
    """A batch of simulator samples whose 17 agent slots are all real (the dense, worst case)."""
    dense = CrowdSimConfig(n_pedestrians=30, room=12.0)
    samples = simulate_samples(4 * batch_size, seed=seed, cfg=dense)
    full = samples.valid[:, :, 8].all(axis=1)
    if full.sum() < batch_size:
        raise RuntimeError("not enough full samples; raise the simulator density")
    return MotionLoader(samples.subset(full.nonzero()[0][:batch_size]), batch_size).collate(
        torch.arange(batch_size).numpy()
    )


def train_throughput(name: str, batch: MotionBatch, n_batches: int, stage: str) -> dict[str, float]:
    torch.manual_seed(0)
    model = UnifiedMotionModel(preset(name)).train()
    steps = pretrain_steps(model) if stage == "pretrain" else finetune_steps(model, "pred")
    optims = [torch.optim.Adam(s.params, lr=1e-4) for s in steps]
    times = []
    for i in range(n_batches + 1):  # the first batch warms up
        start = time.perf_counter()
        for step, opt in zip(steps, optims):
            model.zero_grad(set_to_none=True)
            step.loss(model, batch).backward()
            opt.step()
        if i:
            times.append(time.perf_counter() - start)
    per_batch = statistics.median(times)
    return {"batch_s_median": per_batch, "samples_per_s": len(batch) / per_batch, "batches": n_batches}


@torch.no_grad()
def latency(name: str, batch: MotionBatch, repeats: int) -> dict[str, float]:
    model = UnifiedMotionModel(preset(name)).eval()
    one = MotionBatch(batch.traj[:1], batch.valid[:1])
    for _ in range(3):
        model(one)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        model(one)
        times.append(time.perf_counter() - start)
    return {"ms_median": 1e3 * statistics.median(times), "ms_min": 1e3 * min(times), "repeats": repeats}


@torch.no_grad()
def flops(name: str, batch: MotionBatch, cues: tuple[str, ...] = ()) -> float:
    model = UnifiedMotionModel(preset(name, cues=cues)).eval()
    one = MotionBatch(batch.traj[:1], batch.valid[:1])
    if "box2d" in cues:
        one = MotionBatch(one.traj, one.valid, {"box2d": torch.zeros(1, one.traj.shape[1], 9, 4)},
                          {"box2d": torch.ones(1, one.traj.shape[1], 9, dtype=torch.bool)})
    counter = FlopCounterMode(display=False)
    with counter:
        model(one)
    return float(counter.get_total_flops())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats (a smoke run)")
    parser.add_argument("--configs", default="small,paper", help="configs to time in training")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    n_batches, repeats = (2, 10) if args.quick else (5, 50)
    batch = full_batch(64)
    out: dict[str, Any] = {
        "machine": {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                    "torch_threads": torch.get_num_threads(), "torch": torch.__version__,
                    "load_avg_1m_at_start": os.getloadavg()[0]},
        "simulator": simulator_throughput(2_000 if args.quick else 10_000),
        "params": {n: UnifiedMotionModel(preset(n)).num_params() for n in ("paper", "small", "tiny")},
        "flops_batch1_17_agents": {
            "paper_traj": flops("paper", batch),
            "paper_traj_box2d": flops("paper", batch, ("box2d",)),
            "small_traj": flops("small", batch),
        },
        "latency_batch1_17_agents": {n: latency(n, batch, repeats) for n in ("paper", "small")},
        "train_batch64_17_agents": {
            f"{n}_{stage}": train_throughput(n, batch, n_batches, stage)
            for n in args.configs.split(",") for stage in ("pretrain", "finetune")
        },
    }
    out["machine"]["load_avg_1m_at_end"] = os.getloadavg()[0]
    text = json.dumps(out, indent=2)
    print(text)
    if args.json:
        with open(args.json, "w") as fh:
            fh.write(text + "\n")


if __name__ == "__main__":
    main()
