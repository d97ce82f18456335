"""Exact global top-K threshold vs torch.kthvalue on the concatenated vector (issue 2, section 7).

Each method runs in its own subprocess that first builds the same seeded tensors, then resets the
peak-RSS counter (/proc/self/clear_refs) so the reported extra memory is the method's own.

    python benchmarks/bench_select.py --total 250000000 --tensors 100 --repeats 3
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import machine, python_cmd, run_measured

CHILD = r"""
import json, time, torch
from mergekit_dpt.select import select_topk, keep_count
total, tensors, pct, method = {total}, {tensors}, {pct}, {method!r}
gen = torch.Generator().manual_seed(0)
sizes = [total // tensors + (1 if i < total % tensors else 0) for i in range(tensors)]
model = {{f"layers.{{i}}.weight": torch.randn(s, generator=gen) for i, s in enumerate(sizes)}}
def hwm():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM"):
            return int(line.split()[1]) / 1024
base_rss = hwm()
open("/proc/self/clear_refs", "w").write("5")
start_rss = hwm()
t0 = time.perf_counter()
k = keep_count(total, pct)
if method == "radix":
    thr = select_topk(model, count=k).threshold
else:
    flat = torch.cat([t.reshape(-1).abs() for t in model.values()])
    t1 = time.perf_counter()
    thr = float(torch.kthvalue(flat, total - k + 1).values)
wall = time.perf_counter() - t0
print(json.dumps({{"wall": wall, "threshold": thr, "extra_mib": hwm() - start_rss, "model_mib": base_rss,
                  "kth_only": (time.perf_counter() - t1) if method != "radix" else None}}))
"""


def measure(total: int, tensors: int, pct: float, method: str) -> dict:
    run = run_measured(python_cmd(CHILD.format(total=total, tensors=tensors, pct=pct, method=method)))
    return json.loads(run.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--total", type=int, default=250_000_000)
    parser.add_argument("--tensors", type=int, default=100)
    parser.add_argument("--k", type=float, nargs="+", default=[1.0, 10.0, 50.0])
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    print(f"machine: {machine()}")
    print(f"{args.total:,} float32 coordinates in {args.tensors} tensors; median of {args.repeats} runs each")
    rows = []
    for pct in args.k:
        runs = {"radix": [], "kthvalue": []}
        for _ in range(args.repeats):  # interleaved, so both see the same machine load
            for method in runs:
                runs[method].append(measure(args.total, args.tensors, pct, method))
        radix_wall = statistics.median(r["wall"] for r in runs["radix"])
        kth_wall = statistics.median(r["wall"] for r in runs["kthvalue"])
        kth_only = statistics.median(r["kth_only"] for r in runs["kthvalue"])
        equal = all(r["threshold"] == runs["kthvalue"][0]["threshold"] for r in runs["radix"] + runs["kthvalue"])
        row = {
            "k_percent": pct, "radix_s": radix_wall, "kthvalue_s": kth_wall, "kthvalue_without_cat_s": kth_only,
            "speedup": kth_wall / radix_wall, "speedup_vs_kth_only": kth_only / radix_wall,
            "bit_equal": equal,
            "radix_extra_mib": max(r["extra_mib"] for r in runs["radix"]),
            "kthvalue_extra_mib": max(r["extra_mib"] for r in runs["kthvalue"]),
            "model_mib": runs["radix"][0]["model_mib"],
        }
        rows.append(row)
        print(f"K={pct:g}%: radix {radix_wall:.2f} s, kthvalue {kth_wall:.2f} s (kthvalue alone {kth_only:.2f} s) "
              f"-> {row['speedup']:.1f}x ({row['speedup_vs_kth_only']:.1f}x vs kthvalue alone); bit-equal {equal}; "
              f"extra memory radix {row['radix_extra_mib']:.0f} MiB vs kthvalue {row['kthvalue_extra_mib']:.0f} MiB "
              f"(model {row['model_mib']:.0f} MiB)")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
