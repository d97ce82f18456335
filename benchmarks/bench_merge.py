"""Merge benchmark: dptmerge against the I/O floor, mergekit 0.1.5 and FusionBench 0.2.33, in one run.

For each model size (``--sizes``; default the 220M Llama and a 1.1B one, built into ``--work``, never
committed) this runs, as subprocesses, in interleaved rounds (``--rounds``; the minimum of each is
reported, with each child's peak RSS from ``wait4``):

* ``floor``: ``bench_floor.py``, torch-free: every input read whole, the output written, fsync;
* ``import_torch``: ``python -c "import torch"``; ``help``: ``dptmerge merge --help``;
  ``start``: ``dptmerge merge`` of a one-tensor checkpoint (startup and nothing else);
* single-pass methods: ``linear``, ``task_arithmetic``, the mergekit YAML TIES and DARE-TIES
  (``--recipe``), ``breadcrumbs``, ``della``, ``tswitch``;
* model-wide statistics: ``sparse --k 1``, global TIES K = 20 (``ties``), ``localize_stitch``,
  ``consensus``;
* peers, each in its own venv: ``mergekit-yaml`` on the TIES, DARE-TIES and task-arithmetic YAMLs and
  ``python -c "import mergekit.merge"`` (its import alone); FusionBench's TIES functions
  (``bench_fusionbench.py``: global K = 20, disjoint mean, scaling 1, i.e. our ``ties`` defaults).

A peer runs on a size only if its peak RSS, scaled from the smallest size it ran on, fits in
``--peer-memory-gib`` and in the memory available now; otherwise it is recorded as not run, with the
estimate. Outputs are compared entry by entry with ours (max abs difference, entries beyond 1e-6).
Engine variants (the same merge with one feature switched off, same bytes) run as ``NAME_seq``
(``MERGEKIT_DPT_PIPELINE=0``), ``NAME_wb`` / ``NAME_wbsync`` (write-back while writing, by
``posix_fadvise`` / ``fdatasync`` every 64 MiB), ``NAME_whole`` (large
tensors merged whole), ``ties_twopass`` (the majority sign in a pass of its own) and ``NAME_exactk``
(``MERGEKIT_DPT_FOLD=sign``: the exact top-K selection passes before the merge pass, not folded).
Prints one markdown table per size (ratios to the floor and to the peers) and writes ``--json``::

    python benchmarks/bench_merge.py --work /tmp/bench --json /tmp/bench/merge.json
    python benchmarks/bench_merge.py --sizes tiny --rounds 1 --work /tmp/bench-tiny   # the harness, quickly

The children run with bytecode caching on, as an installed package has it (``PYTHONDONTWRITEBYTECODE``
is dropped for them); each startup command runs once untimed first, so the caches exist.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _bench_models import SIZES, build_models, compare, write_recipes  # noqa: E402
from _bench_report import machine_info, markdown  # noqa: E402
from _measure import add_llama_arguments  # noqa: E402

SINGLE = ["linear", "task_arithmetic", "ties_yaml", "dare_yaml", "breadcrumbs", "della", "tswitch"]
MODEL_WIDE = ["sparse", "ties", "localize_stitch", "consensus"]
PEERS = ["mergekit_ta", "mergekit_ties", "mergekit_dare", "fusionbench_ties"]
SEQUENTIAL = ["linear", "ties_yaml", "sparse"]  # also run with MERGEKIT_DPT_PIPELINE=0 (name_seq)
VARIANTS = {  # the same merge with one engine feature switched off (same bytes): what the feature gains
    "_seq": ({"MERGEKIT_DPT_PIPELINE": "0"}, SEQUENTIAL),
    "_wb": ({"MERGEKIT_DPT_WRITEBACK": "fadvise"}, ["linear", "task_arithmetic"]),  # write-back while writing
    "_wbsync": ({"MERGEKIT_DPT_WRITEBACK": "fdatasync"}, ["linear", "task_arithmetic"]),
    "_whole": ({"MERGEKIT_DPT_PIECES": "0"}, ["linear", "ties"]),  # large tensors merged whole
    "_twopass": ({"MERGEKIT_DPT_FOLD": "0"}, ["ties"]),  # the majority sign in a pass of its own
    "_exactk": ({"MERGEKIT_DPT_FOLD": "sign"}, ["ties", "sparse", "localize_stitch"]),  # top-K passes first
}
STARTUP = ["import_torch", "mergekit_import", "help", "start"]
PAIRS = {"task_arithmetic": "mergekit_ta", "ties_yaml": "mergekit_ties", "dare_yaml": "mergekit_dare",
         "ties": "fusionbench_ties"}  # ours -> its peer with the same semantics
RANDOM = {"dare_yaml"}  # mergekit draws DARE's drops unseeded: outputs are not compared


@dataclass
class Contestant:
    name: str
    cmd: list[str]
    output: Path | None = None  # removed before each run
    family: str = ""  # "floor" | "startup" | "single" | "model_wide" | "sequential" | "peer"
    runs: list[dict[str, Any]] = field(default_factory=list)
    env: dict[str, str] = field(default_factory=dict)  # on top of the children's environment


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_llama_arguments(ap)  # the "custom" size
    ap.add_argument("--sizes", default="220m,1.1b", help=f"comma-separated: {', '.join(SIZES)}, custom")
    ap.add_argument("--work", "--workdir", dest="work", type=Path, default=Path("/tmp/bench_merge"))
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (the minimum is reported)")
    ap.add_argument("--only", default="", help="comma-separated contestants (default: all)")
    ap.add_argument("--skip", default="", help="comma-separated contestants to leave out")
    ap.add_argument("--mergekit-venv", type=Path, default=Path("/tmp/mk-venv"))
    ap.add_argument("--fusionbench-venv", type=Path, default=Path("/tmp/fb-venv"))
    ap.add_argument("--peer-memory-gib", type=float, default=24.0)
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    return ap.parse_args(argv)


def contestants(args: argparse.Namespace, root: Path, out: Path, tiny: Path) -> list[Contestant]:
    py = sys.executable
    base, ft1, ft2 = root / "base", root / "ft1", root / "ft2"
    recipes = write_recipes(out, base, ft1, ft2)
    dpt = [py, "-m", "mergekit_dpt.cli", "merge", "--quiet", "--overwrite"]
    inputs = ["--base", str(base), str(ft1), str(ft2)]
    ours = {"linear": ["--method", "linear"], "task_arithmetic": ["--method", "task_arithmetic"],
            "ties_yaml": ["--recipe", str(recipes["ties"])], "dare_yaml": ["--recipe", str(recipes["dare_ties"])],
            "breadcrumbs": ["--method", "breadcrumbs"], "della": ["--method", "della", "--seed", "1"],
            "tswitch": ["--method", "tswitch"], "sparse": ["--method", "sparse", "--k", "1"],
            "ties": ["--method", "ties", "--k", "20"], "localize_stitch": ["--method", "localize_stitch"],
            "consensus": ["--method", "consensus"]}
    runs = [Contestant("floor", [py, str(HERE / "bench_floor.py"), str(out / "floor.safetensors"), str(base),
                                 str(ft1), str(ft2)], out / "floor.safetensors", "floor"),
            Contestant("import_torch", [py, "-c", "import torch"], family="startup"),
            Contestant("help", [py, "-m", "mergekit_dpt.cli", "merge", "--help"], family="startup"),
            Contestant("start", [*dpt, "--method", "ties", "--base", str(tiny / "base"), str(tiny / "ft1"),
                                 str(tiny / "ft2"), "-o", str(out / "start")], out / "start", "startup")]
    for name, extra in ours.items():
        via_recipe = extra[0] == "--recipe"
        cmd = [*dpt, *extra, "-o", str(out / name)] if via_recipe else [*dpt, *extra, *inputs, "-o", str(out / name)]
        runs.append(Contestant(name, cmd, out / name, "single" if name in SINGLE else "model_wide"))
        for suffix, (env, methods) in VARIANTS.items():
            if name in methods:
                variant = f"{name}{suffix}"
                runs.append(Contestant(variant, [*cmd[:-1], str(out / variant)], out / variant, "sequential", env=env))
    mk = args.mergekit_venv / "bin"
    runs.append(Contestant("mergekit_import", [str(mk / "python"), "-c", "import mergekit.merge"], family="startup"))
    for name, recipe in (("mergekit_ta", "task_arithmetic"), ("mergekit_ties", "ties"), ("mergekit_dare", "dare_ties")):
        runs.append(Contestant(name, [str(mk / "mergekit-yaml"), str(recipes[recipe]), str(out / name),
                                      "--no-copy-tokenizer", "--no-write-model-card", "--quiet"], out / name, "peer"))
    fb = out / "fusionbench_ties.safetensors"
    files = [str(f / "model.safetensors") for f in (base, ft1, ft2)]
    runs.append(Contestant("fusionbench_ties", [str(args.fusionbench_venv / "bin" / "python"),
                                                str(HERE / "bench_fusionbench.py"), str(fb), *files,
                                                "--k", "20", "--merge-func", "mean"], fb, "peer"))
    wanted = {w for w in args.only.split(",") if w} or {c.name for c in runs}
    skip = {w for w in args.skip.split(",") if w}
    return [c for c in runs if c.name in wanted and c.name not in skip]


def child_env() -> dict[str, str]:
    """The children's environment: bytecode cached as an installed package has it (no
    PYTHONDONTWRITEBYTECODE, no cache prefix that would hide the venvs' own caches)."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONDONTWRITEBYTECODE", "PYTHONPYCACHEPREFIX")}
    env["SOURCE_DATE_EPOCH"] = "1700000000"
    return env


def measured(cmd: list[str], env: dict[str, str], log: Path) -> dict[str, Any]:
    """Wall seconds and peak RSS (MiB) of ``cmd`` itself, from ``/usr/bin/time`` (a child of ours would
    report the pages it shares with this process before exec)."""
    start = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-f", "%M", "-o", str(log), *cmd], capture_output=True, text=True,
                          env=env)
    wall = time.perf_counter() - start
    if proc.returncode != 0:
        raise RuntimeError(f"exit {proc.returncode}: {proc.stderr[-2000:]}")
    rss_kib = int(log.read_text().split()[-1])
    out: dict[str, Any] = {"wall_s": round(wall, 3), "peak_rss_mib": round(rss_kib / 1024, 1)}
    last = proc.stdout.strip().splitlines()[-1:] or [""]
    if last[0].startswith("{"):  # a child that reports its own times (bench_fusionbench.py: its import)
        out["reported"] = json.loads(last[0])
    return out


def available_gib() -> float:
    for line in Path("/proc/meminfo").read_text().splitlines():
        if line.startswith("MemAvailable:"):
            return int(line.split()[1]) / 2**20
    return float("inf")


def too_big(c: Contestant, size_bytes: int, seen: dict[str, tuple[int, float]], limit_gib: float) -> str | None:
    """Why peer ``c`` is not run at this size (its RSS scaled from a smaller size), or None."""
    if c.family != "peer" or c.name not in seen:
        return None
    bytes_then, rss_mib = seen[c.name]
    estimate = rss_mib / 1024 * size_bytes / bytes_then
    room = min(limit_gib, available_gib())
    if estimate <= room:
        return None
    return (f"not run: out of memory expected ({estimate:.1f} GiB estimated from {rss_mib / 1024:.1f} GiB at "
            f"{bytes_then / 1e9:.2f} GB a file; limit {limit_gib:g} GiB, {available_gib():.1f} GiB available now)")


def run_size(args: argparse.Namespace, label: str, size: dict[str, int], seen: dict[str, tuple[int, float]]) -> dict:
    root = args.work / f"h{size['hidden']}_l{size['layers']}_i{size['intermediate']}_v{size['vocab']}"
    base, ft1, ft2 = build_models(root, size)
    tiny = args.work / "start_model"
    build_models(tiny, {"hidden": 8, "layers": 1, "intermediate": 16, "vocab": 16, "heads": 2})
    out = args.work / "out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    file_bytes = (base / "model.safetensors").stat().st_size
    runs = contestants(args, root, out, tiny)
    skipped = {c.name: why for c in runs if (why := too_big(c, file_bytes, seen, args.peer_memory_gib))}
    env = child_env()
    for c in runs:  # bytecode caches written, nothing timed
        if c.family == "startup":
            subprocess.run(c.cmd, capture_output=True, env=env)
    for r in range(args.rounds):
        for c in runs:
            if c.name in skipped:
                continue
            if c.output is not None:
                shutil.rmtree(c.output, ignore_errors=True) if c.output.is_dir() else c.output.unlink(missing_ok=True)
            try:
                run = measured(c.cmd, {**env, **c.env}, out / f"{c.name}.time")
            except RuntimeError as exc:
                skipped[c.name] = f"failed: {str(exc)[-300:]}"
                continue
            c.runs.append(run)
            if c.output is not None and not _compared(c.name, skipped):  # keep only outputs compared at the end
                shutil.rmtree(c.output, ignore_errors=True) if c.output.is_dir() else c.output.unlink(missing_ok=True)
            print(f"[{label} round {r + 1}] {c.name:18s} {run['wall_s']:8.2f} s {run['peak_rss_mib']:9.1f} MiB",
                  flush=True)
    result: dict[str, Any] = {"size": size, "file_bytes": file_bytes, "contestants": {}, "not_run": skipped}
    for c in runs:
        if c.runs:
            best = min(c.runs, key=lambda x: x["wall_s"])
            result["contestants"][c.name] = {"family": c.family, "wall_s": best["wall_s"],
                                             "reported": best.get("reported", {}),
                                             "peak_rss_mib": max(x["peak_rss_mib"] for x in c.runs),
                                             "rounds": c.runs, "command": " ".join(c.cmd)}
            if c.family == "peer":
                seen.setdefault(c.name, (file_bytes, max(x["peak_rss_mib"] for x in c.runs)))
    result["equality"] = equalities(runs, skipped, base, [ft1, ft2])
    return result


def _compared(name: str, skipped: dict[str, str]) -> bool:
    """Whether the output of ``name`` is compared entry by entry at the end (the 1.1B model's outputs are
    4.4 GB each: the others are removed as soon as they are timed)."""
    return any(name in (ours, peer) and ours not in skipped and peer not in skipped
               for ours, peer in PAIRS.items() if ours not in RANDOM)


def equalities(runs: list[Contestant], skipped: dict[str, str], base: Path, fts: list[Path]) -> dict[str, Any]:
    by_name = {c.name: c for c in runs if c.runs and c.name not in skipped}
    out = {}
    for ours, peer in PAIRS.items():
        if ours not in RANDOM and ours in by_name and peer in by_name and by_name[ours].output and by_name[peer].output:
            ties = (base, fts, 20.0) if ours == "ties_yaml" else None
            out[f"{ours} vs {peer}"] = compare(by_name[ours].output, by_name[peer].output, ties)  # type: ignore[arg-type]
    return out


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    results: dict[str, Any] = {"machine": machine_info(), "sizes": {}}
    seen: dict[str, tuple[int, float]] = {}
    for label in [s for s in args.sizes.split(",") if s]:
        size = SIZES[label] if label in SIZES else {k: getattr(args, k) for k in SIZES["tiny"]}
        results["sizes"][label] = run_size(args, label, size, seen)
        print(markdown(label, results["sizes"][label]), flush=True)
    text = json.dumps(results, indent=2, default=str)
    if args.json:
        args.json.write_text(text)
    print(text)


if __name__ == "__main__":
    main()
