"""Every mergekit example fixture through mergekit and through dptmerge: equality, time, peak memory.

Needs mergekit in its own virtual environment (torch pinned to the version we test with)::

    python -m venv /tmp/mk-venv
    /tmp/mk-venv/bin/pip install torch==2.13.0 && /tmp/mk-venv/bin/pip install mergekit==0.1.5
    python benchmarks/bench_mergekit_compat.py --mergekit /tmp/mk-venv/bin/mergekit-yaml --hidden 512

The models are built locally (tests/merge/mergekit_examples/models.py; ``--hidden``/``--vocab`` scale
them). Each tool runs in a fresh process, timed by wall clock, with its peak RSS read from
``getrusage`` of that child. Outputs are compared tensor by tensor: equal names and shapes, and the
largest absolute difference (the table's tolerance is 1e-6 for float32).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
FIXTURES = ROOT / "tests" / "merge" / "mergekit_examples"
TOLERANCE = 1e-6
RANDOM = {"dare_ties", "dare_linear", "della", "della_linear"}  # random drops: mergekit's RNG is not ours
MEASURE = ("import resource, subprocess, sys, time\n"
           "t = time.perf_counter(); r = subprocess.run(sys.argv[1:], capture_output=True, text=True)\n"
           "print(__import__('json').dumps({'rc': r.returncode, 'seconds': time.perf_counter() - t, "
           "'rss_kib': resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss, 'err': r.stderr[-2000:]}))\n")
OURS = ("import sys\nfrom mergekit_dpt.merge.recipes import load_recipe, write_recipe\n"
        "write_recipe(load_recipe(sys.argv[1]), sys.argv[2], overwrite=True)\n")


def measured(cmd: list[str], cwd: Path) -> dict[str, Any]:
    """Run ``cmd`` in a fresh measuring process: exit code, wall seconds, peak RSS (KiB) of the child."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    out = subprocess.run([sys.executable, "-c", MEASURE, *cmd], cwd=cwd, capture_output=True, text=True, check=True,
                         env=env)
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def load(folder: Path) -> dict[str, Any]:
    from mergekit_dpt.io import open_checkpoint

    with open_checkpoint(folder) as ckpt:
        return {k: ckpt.get_tensor(k) for k in ckpt.keys()}


def compare(ours: dict[str, Any], theirs: dict[str, Any]) -> tuple[str, float, list[str]]:
    """(verdict, largest |difference|, the tensors over the tolerance)."""
    if set(ours) != set(theirs):
        missing, extra = sorted(set(theirs) - set(ours)), sorted(set(ours) - set(theirs))
        return f"names differ (missing {missing[:3]}, extra {extra[:3]})", float("nan"), []
    worst, over = 0.0, []
    for key, value in theirs.items():
        if tuple(ours[key].shape) != tuple(value.shape):
            return f"shape of {key} differs", float("nan"), []
        diff = float((ours[key].double() - value.double()).abs().max()) if value.numel() else 0.0
        worst = max(worst, diff)
        if diff > TOLERANCE:
            over.append(key)
    return ("equal" if not over else f"{len(over)} tensors over {TOLERANCE:g}"), worst, over


def _cuts(params: Any, task: int, n: int) -> list[int]:
    """The ranks (by descending magnitude) where a trim cuts one task's delta of ``n`` entries."""
    from mergekit_dpt.merge.methods.breadcrumbs import _mergekit_counts

    if hasattr(params, "gamma"):  # breadcrumbs in mergekit mode: outliers above, the kept window below
        counts = _mergekit_counts(n, params.k[task], params.gamma[task])
        return [] if counts is None else [counts[0], counts[0] + counts[1]]
    return [max(1, int(n * params.k[task] // 100))]


def threshold_ties(work: Path, name: str, keys: list[str]) -> int:
    """How many of ``keys`` have, for some task, equal magnitudes on both sides of the trim's cut
    (mergekit's unstable argsort keeps either one; we keep the first by position)."""
    import torch

    from mergekit_dpt.merge.recipes import load_recipe
    from mergekit_dpt.merge.recipes.run import open_layout, resolver
    from mergekit_dpt.merge.registry import get_method

    here = os.getcwd()
    os.chdir(work)  # model paths are relative to the config's folder, as mergekit resolves them
    recipe = load_recipe(name)
    layout = open_layout(recipe.config)
    try:
        resolve, found = resolver(layout, get_method(recipe.method)), 0
        planned = layout.by_name()
        for key in keys:
            params = resolve(key)[0]
            sources = dict(planned[key].sources)
            base = layout.stores[recipe.config.base].get_tensor(sources[recipe.config.base]).reshape(-1)
            for t, model in enumerate(layout.tasks):
                delta = (layout.stores[model].get_tensor(sources[model]).reshape(-1) - base).abs()
                ranked = torch.sort(delta, descending=True).values
                if any(0 < c < delta.numel() and ranked[c - 1] == ranked[c] for c in _cuts(params, t, delta.numel())):
                    found += 1
                    break
        return found
    finally:
        layout.close()
        os.chdir(here)


def run_fixture(name: str, work: Path, mergekit: str) -> dict[str, Any]:
    import yaml

    config = FIXTURES / name
    shutil.copy(config, work / name)
    stem = name.removesuffix(".yml")
    theirs = measured([mergekit, name, f"mk-{stem}", "--no-copy-tokenizer", "--no-write-model-card",
                       "--allow-crimes", "--lora-merge-cache", f"mk-lora-cache-{stem}"], work)
    ours = measured([sys.executable, "-c", OURS, name, f"dpt-{stem}"], work)
    method = yaml.safe_load(config.read_text())["merge_method"]
    row = {"fixture": name, "method": method, "mergekit": theirs, "dptmerge": ours}
    if theirs["rc"] or ours["rc"]:
        row["verdict"] = "failed: " + (theirs["err"] if theirs["rc"] else ours["err"]).strip().splitlines()[-1]
        return row
    verdict, worst, over = compare(load(work / f"dpt-{stem}"), load(work / f"mk-{stem}"))
    if method in RANDOM and over:
        verdict += " (random drop: mergekit's torch.bernoulli stream is not our seeded generator)"
    elif method in ("ties", "breadcrumbs", "breadcrumbs_ties") and over:
        tied = threshold_ties(work, name, over)
        verdict += f", {tied} of them with equal magnitudes at the trim's cut (mergekit's unstable sort)"
    row.update(verdict=verdict, max_abs_diff=worst)
    return row


def _models_of(names: list[str]) -> tuple[str, ...]:
    """The model names the fixtures refer to (only those are built)."""
    import yaml

    found: list[str] = []
    for name in names:
        doc = yaml.safe_load((FIXTURES / name).read_text())
        found += [doc["base_model"]] if doc.get("base_model") else []
        found += [m["model"] for m in doc.get("models", [])]
        found += [src["model"] for s in doc.get("slices", []) for src in s["sources"]]
    return tuple(dict.fromkeys(part for ref in found for part in ref.split("+")))  # MODEL+LORA: both


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| fixture | method | equality (max abs diff) | mergekit s | dptmerge s | speed-up | "
             "mergekit peak RSS MiB | dptmerge peak RSS MiB |", "|---|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        mk, ours = r["mergekit"], r["dptmerge"]
        diff = f" ({r['max_abs_diff']:.2g})" if "max_abs_diff" in r else ""
        lines.append(f"| {r['fixture']} | {r['method']} | {r['verdict']}{diff} | {mk['seconds']:.2f} | "
                     f"{ours['seconds']:.2f} | {mk['seconds'] / ours['seconds']:.1f}x | {mk['rss_kib'] / 1024:.0f} | "
                     f"{ours['rss_kib'] / 1024:.0f} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mergekit", default="/tmp/mk-venv/bin/mergekit-yaml", help="mergekit-yaml of mergekit 0.1.5")
    parser.add_argument("--hidden", type=int, default=16, help="hidden size of the models (16: the test fixtures)")
    parser.add_argument("--vocab", type=int, default=64)
    parser.add_argument("--layers", type=int, default=6)
    parser.add_argument("--only", nargs="*", help="fixture file names (default: all)")
    parser.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = parser.parse_args()
    sys.path.insert(0, str(ROOT))
    from tests.merge.mergekit_examples.models import build_models

    names = args.only or sorted(p.name for p in FIXTURES.glob("*.yml"))
    with tempfile.TemporaryDirectory(prefix="mk-compat-") as tmp:
        work = Path(tmp)
        build_models(work, _models_of(names), layers=args.layers, hidden=args.hidden, vocab=args.vocab)
        rows = [run_fixture(name, work, args.mergekit) for name in names]
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=2, default=str))


if __name__ == "__main__":
    main()
