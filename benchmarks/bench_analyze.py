"""``dptmerge analyze`` of two large float32 task vectors vs an I/O floor (issue 2, section 7).

Writes two seeded task-vector files (default 1 GiB each, ~100 tensors), then measures side by side,
interleaved: the I/O floor (read both files once into a buffer and take |x|) and
``dptmerge analyze A B --k 1,10,25,50 --json``, each in a fresh subprocess (wall time, peak RSS).
Files stay in the page cache between runs, so all numbers are warm-cache numbers.

    python benchmarks/bench_analyze.py --mib 1024 --repeats 3
"""

from __future__ import annotations

import argparse
import json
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--mib", type=int, default=1024, help="size of each task-vector file")
    parser.add_argument("--tensors", type=int, default=100)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--k", default="1,10,25,50")
    args = parser.parse_args()
    WORK.mkdir(exist_ok=True)
    n = args.mib * 2**20 // 4
    paths = [WORK / f"tau_{name}_{args.mib}.safetensors" for name in ("plan", "pred")]
    for seed, path in enumerate(paths):
        if not path.exists():
            run_measured(python_cmd(MAKE.format(n=n, tensors=args.tensors, seed=seed, path=str(path))))
    print(f"machine: {machine()}")
    print(f"two task vectors of {n:,} float32 coordinates ({args.mib} MiB each), K = {args.k}")
    dptmerge = [sys.executable, "-m", "mergekit_dpt.cli", "analyze", *map(str, paths), "--k", args.k, "--json", "-q"]
    floors, analyses, rss, floor_rss = [], [], [], []
    report = None
    for _ in range(args.repeats):
        f = run_measured(python_cmd(FLOOR.format(paths=[str(p) for p in paths])))
        a = run_measured(dptmerge)
        floors.append(f.wall_s)
        floor_rss.append(f.peak_rss_mib)
        analyses.append(a.wall_s)
        rss.append(a.peak_rss_mib)
        report = json.loads(a.stdout)
    floor, wall = statistics.median(floors), statistics.median(analyses)
    result = {
        "mib_per_file": args.mib, "coordinates": n, "floor_s": floor, "analyze_s": wall, "ratio": wall / floor,
        "analyze_peak_rss_mib": max(rss), "floor_peak_rss_mib": max(floor_rss),
        "overlap": {r["k"]: r["overlap_percent"] for r in report["results"]} if report else None,
    }
    print(f"I/O floor {floor:.2f} s, analyze {wall:.2f} s -> {wall / floor:.2f}x the floor; "
          f"peak RSS analyze {max(rss):.0f} MiB (floor {max(floor_rss):.0f} MiB)")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
