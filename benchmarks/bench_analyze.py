"""``dptmerge analyze`` of two large float32 task vectors vs an I/O floor (issue 2, section 7).

Writes two seeded task-vector files (default 1 GiB each, ~100 tensors), then measures side by side,
interleaved, each in a fresh subprocess (wall time, peak RSS):

- the floor of issue 13: a torch-free read of both files whole (plain Python, 64 MiB ``readinto``)
  plus the time of ``python -c "import torch"`` (both measured in the same run);
- the older floor of issue 2: read both files with torch into a buffer and take |x|;
- ``dptmerge analyze A B --k 1,10,25,50 --json``;
- with ``--baseline DIR``: the same command run from another copy of the package (``PYTHONPATH=DIR``,
  e.g. an older commit's tree), in the same rounds, and its ``--json`` output compared byte for byte.

Files stay in the page cache between runs, so all numbers are warm-cache numbers. Each round runs every
contestant once (the order alternates between rounds); the table reports medians and minima.

    python benchmarks/bench_analyze.py --mib 1024 --repeats 3
    python benchmarks/bench_analyze.py --mib 1024 --repeats 4 --baseline /tmp/old   # before / after
    python benchmarks/bench_analyze.py --mib 64 --repeats 1 --workdir /tmp/bench   # a quick check
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import machine, python_cmd, run_measured

WORK = Path(__file__).resolve().parent / "_work"

MAKE = r"""
import torch
from mergekit_dpt.io import CheckpointWriter, TensorInfo
from mergekit_dpt.provenance import provenance
n, tensors, seed, path = {n}, {tensors}, {seed}, {path!r}
sizes = [n // tensors + (1 if i < n % tensors else 0) for i in range(tensors)]
gen = torch.Generator().manual_seed(seed)
specs = [TensorInfo(f"model.layers.{{i // 4}}.p{{i % 4}}.weight", (s,), torch.float32) for i, s in enumerate(sizes)]
meta = provenance("task_vector", base={{"name": "bench"}})
with CheckpointWriter(path, specs, meta) as w:
    for spec in specs:
        w.write(spec.name, torch.randn(spec.shape, generator=gen) * 0.01)
"""

FLOOR = r"""
import torch
from mergekit_dpt.io import open_checkpoint
for path in {paths!r}:
    with open_checkpoint(path) as ckpt:
        buf = torch.empty(max(ckpt.info(k).numel for k in ckpt.keys()))
        out = torch.empty_like(buf)
        for k in ckpt.keys():
            t = ckpt.get_tensor(k, out=buf)
            torch.abs(t, out=out[: t.numel()].view(t.shape))
"""

READ = r"""
buf = bytearray(64 << 20)
view = memoryview(buf)
for path in {paths!r}:
    with open(path, "rb", buffering=0) as f:
        while f.readinto(view):
            pass
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mib", type=int, default=1024, help="size of each task-vector file")
    parser.add_argument("--tensors", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--k", default="1,10,25,50")
    parser.add_argument("--workdir", type=Path, default=WORK, help="where the task-vector files are written")
    parser.add_argument("--baseline", type=Path, default=None,
                        help="a folder holding another mergekit_dpt (run with PYTHONPATH) to compare against")
    args = parser.parse_args()
    args.workdir.mkdir(parents=True, exist_ok=True)
    n = args.mib * 2**20 // 4
    paths = [args.workdir / f"tau_{name}_{args.mib}.safetensors" for name in ("plan", "pred")]
    for seed, path in enumerate(paths):
        if not path.exists():
            run_measured(python_cmd(MAKE.format(n=n, tensors=args.tensors, seed=seed, path=str(path))))
    print(f"machine: {machine()}; load average at the start: {os.getloadavg()[0]:.1f}")
    print(f"two task vectors of {n:,} float32 coordinates ({args.mib} MiB each), K = {args.k}")
    dptmerge = [sys.executable, "-m", "mergekit_dpt.cli", "analyze", *map(str, paths), "--k", args.k, "--json", "-q"]
    contestants = {
        "read": (python_cmd(READ.format(paths=[str(p) for p in paths])), None),
        "import_torch": (python_cmd("import torch"), None),
        "read_abs": (python_cmd(FLOOR.format(paths=[str(p) for p in paths])), None),
        "analyze": (dptmerge, {"PYTHONSAFEPATH": "1"}),
    }
    if args.baseline is not None:  # PYTHONSAFEPATH: ``-m`` would otherwise put the current folder first
        contestants["analyze_baseline"] = (dptmerge, {"PYTHONPATH": str(args.baseline.resolve()),
                                                      "PYTHONSAFEPATH": "1"})
    runs: dict[str, list] = {name: [] for name in contestants}
    cpu: dict[str, list[float]] = {name: [] for name in contestants}
    outputs: dict[str, set[str]] = {"analyze": set(), "analyze_baseline": set()}
    for round_ in range(args.repeats):
        order = list(contestants) if round_ % 2 == 0 else list(reversed(contestants))
        for name in order:
            cmd, env = contestants[name]
            before = resource.getrusage(resource.RUSAGE_CHILDREN)
            runs[name].append(run_measured(cmd, env))
            after = resource.getrusage(resource.RUSAGE_CHILDREN)  # the child's user + system time
            cpu[name].append(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)
            if name in outputs:
                outputs[name].add(runs[name][-1].stdout)
    result = summarize(args, n, runs, outputs)
    result["min_cpu_s"] = {name: min(values) for name, values in cpu.items()}
    result["load_average_end"] = os.getloadavg()[0]  # other jobs on the machine skew every wall time
    print("CPU seconds (minima): " + ", ".join(f"{k} {v:.2f}" for k, v in result["min_cpu_s"].items())
          + f"; load average at the end: {result['load_average_end']:.1f}")
    print(json.dumps(result))


def summarize(args: argparse.Namespace, n: int, runs: dict[str, list], outputs: dict[str, set[str]]) -> dict:
    """Medians and minima of every contestant, the ratios to the floor, and the output comparison."""
    wall = {name: statistics.median(r.wall_s for r in runs[name]) for name in runs}
    best = {name: min(r.wall_s for r in runs[name]) for name in runs}
    rss = {name: max(r.peak_rss_mib for r in runs[name]) for name in runs}
    floor, floor_min = wall["read"] + wall["import_torch"], best["read"] + best["import_torch"]
    report = json.loads(next(iter(outputs["analyze"])))
    result = {
        "mib_per_file": args.mib, "coordinates": n, "wall_s": wall, "min_wall_s": best, "peak_rss_mib": rss,
        "floor_s": floor, "ratio": wall["analyze"] / floor, "ratio_min": best["analyze"] / floor_min,
        "ratio_to_read_abs": wall["analyze"] / wall["read_abs"],
        "overlap": {r["k"]: r["overlap_percent"] for r in report["results"]},
        "outputs_stable": len(outputs["analyze"]) == 1,
    }
    line = (f"floor {floor:.2f} s (torch-free read {wall['read']:.2f} s + import torch {wall['import_torch']:.2f} s), "
            f"analyze {wall['analyze']:.2f} s -> {result['ratio']:.2f}x the floor (minima: {result['ratio_min']:.2f}x; "
            f"{result['ratio_to_read_abs']:.2f}x the torch read + |x| of issue 2: {wall['read_abs']:.2f} s); "
            f"peak RSS analyze {rss['analyze']:.0f} MiB")
    if outputs["analyze_baseline"]:
        result["baseline_ratio"] = wall["analyze_baseline"] / floor
        result["baseline_ratio_min"] = best["analyze_baseline"] / floor_min
        result["json_identical"] = outputs["analyze"] == outputs["analyze_baseline"]
        line += (f"\nbaseline analyze {wall['analyze_baseline']:.2f} s -> {result['baseline_ratio']:.2f}x the floor "
                 f"(minima: {result['baseline_ratio_min']:.2f}x), peak RSS {rss['analyze_baseline']:.0f} MiB; "
                 f"--json output byte-identical: {result['json_identical']}")
    print(line)
    return result


if __name__ == "__main__":
    main()
