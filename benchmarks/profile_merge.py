"""Where a merge's time goes: read / compute / write (and the statistics passes), per method.

Runs merges in this process with plain timers wrapped around the engine's stage functions
(exclusive times: a read inside a compute is counted as a read), once with the pipeline on and
once with it off (``MERGEKIT_DPT_PIPELINE=0``: the stages one after the other, so each stage's time
is what it costs on its own). Times of the reader and writer threads are summed per stage, so with
the pipeline on the stages add up to more than the wall time; the difference is the overlap::

    python benchmarks/profile_merge.py --work /tmp/bench_merge --size 220m --methods ties,sparse,linear

The checkpoints are those of ``bench_merge.py`` (built there if missing).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _bench_models import SIZES, build_models  # noqa: E402

METHODS: dict[str, dict[str, Any]] = {
    "linear": {}, "task_arithmetic": {}, "ties_tensor": {"method": "ties", "k": 20, "scope": "tensor"},
    "breadcrumbs": {}, "della": {"seed": 1}, "tswitch": {}, "dare_ties": {"p": 0.5, "k": 20, "seed": 1},
    "sparse": {"k": 1}, "ties": {"k": 20}, "localize_stitch": {}, "consensus": {},
}


class StageTimers:
    """Exclusive seconds per stage, summed over threads (a nested stage is not counted in its parent)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self._local = threading.local()
        self._lock = threading.Lock()

    def wrap(self, stage: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        @functools.wraps(fn)
        def timed(*args: Any, **kwargs: Any) -> Any:
            stack = self._local.__dict__.setdefault("stack", [])
            stack.append(0.0)
            start = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = time.perf_counter() - start
                children = stack.pop()
                if stack:
                    stack[-1] += elapsed
                with self._lock:
                    self.seconds[stage] += elapsed - children
        return timed


@contextmanager
def instrumented(timers: StageTimers) -> Iterator[None]:
    from mergekit_dpt.io import writer
    from mergekit_dpt.merge import engine, reading

    targets = [(reading.InputSet, "fetch", "read"), (reading.InputSet, "fetch_range", "read"),
               (reading.InputSet, "read_base", "read"),
               (reading.InputSet, "read_delta", "read"), (reading.InputSet, "read_copy", "read"),
               (reading.InputSet, "sample_delta", "read"), (engine.TensorMerger, "merge", "compute"),
               (engine.TensorMerger, "majority_contribution", "compute"),
               (engine.TensorMerger, "copy", "compute"), (writer.CheckpointWriter, "write", "write"),
               (writer.CheckpointWriter, "write_part", "write"), (writer.CheckpointWriter, "patch", "write"),
               (writer.CheckpointWriter, "__exit__", "write (fsync, commit)")]
    saved = [(cls, name, getattr(cls, name)) for cls, name, _ in targets]
    stats_fn = engine.compute_statistics
    try:
        for cls, name, stage in targets:
            setattr(cls, name, timers.wrap(stage, getattr(cls, name)))
        engine.compute_statistics = timers.wrap("statistics passes", stats_fn)
        from mergekit_dpt.merge import api
        api.compute_statistics = engine.compute_statistics  # type: ignore[attr-defined]
        yield
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)
        engine.compute_statistics = stats_fn
        api.compute_statistics = stats_fn  # type: ignore[attr-defined]


def bytes_read() -> int:
    """This process's bytes read so far (``rchar`` of /proc/self/io: every read call, cached or not)."""
    for line in Path("/proc/self/io").read_text().splitlines():
        if line.startswith("rchar:"):
            return int(line.split()[1])
    return 0


def profile(method: str, params: dict[str, Any], root: Path, out: Path, pipeline: bool) -> dict[str, Any]:
    from mergekit_dpt.merge import write_merge

    os.environ["MERGEKIT_DPT_PIPELINE"] = "1" if pipeline else "0"
    params = dict(params)
    name = params.pop("method", method)
    timers = StageTimers()
    inputs = sum((root / f / "model.safetensors").stat().st_size for f in ("base", "ft1", "ft2"))
    before, start = bytes_read(), time.perf_counter()
    with instrumented(timers):
        write_merge(name, root / "base", [root / "ft1", root / "ft2"], out, overwrite=True, **params)
    wall = time.perf_counter() - start
    passes = (bytes_read() - before) / inputs
    return {"method": method, "pipeline": pipeline, "wall_s": round(wall, 3), "input_reads": round(passes, 3),
            **{k: round(v, 3) for k, v in sorted(timers.seconds.items())}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("/tmp/bench_merge"))
    ap.add_argument("--size", default="220m", choices=list(SIZES))
    ap.add_argument("--methods", default=",".join(METHODS))
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)  # dptmerge merge's --threads default
    size = SIZES[args.size]
    root = args.work / f"h{size['hidden']}_l{size['layers']}_i{size['intermediate']}_v{size['vocab']}"
    build_models(root, size)
    rows = []
    for method in args.methods.split(","):
        for pipeline in (True, False):
            row = profile(method, METHODS[method], root, args.work / "profile_out", pipeline)
            rows.append(row)
            print(json.dumps(row), flush=True)
    print("\n| method | pipeline | wall | bytes read / input bytes | statistics (compute) | read | compute "
          "| write | fsync, commit |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        cells = [f"{r.get(k, 0):.2f}" for k in ("wall_s", "input_reads", "statistics passes", "read", "compute",
                                                  "write", "write (fsync, commit)")]
        print(f"| {r['method']} | {'on' if r['pipeline'] else 'off'} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
