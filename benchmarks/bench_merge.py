"""Merge benchmark: dptmerge vs an I/O floor and mergekit 0.1.5, side by side in one run.

Builds a Llama-style checkpoint with transformers (``LlamaForCausalLM``, ``save_pretrained``,
safetensors; about 200M float32 parameters at the default size) and two fine-tunes made of seeded
perturbations of it, warms the page cache, then runs every contestant as a subprocess under
``/usr/bin/time -v`` (wall time, peak RSS):

* ``io_floor``: read the three inputs tensor by tensor and write one output (the floor any merge pays);
* ``ties``: ``dptmerge merge --method ties --k 20 -p scope=tensor`` (per-tensor density 0.2);
* ``sparse``: ``dptmerge merge --method sparse --k 1`` (global scope, exact selection);
* ``ties_yaml``: ``dptmerge merge --recipe ties.yml`` (the mergekit YAML, mergekit's semantics);
* ``mergekit``: ``mergekit-yaml ties.yml`` with mergekit 0.1.5 from a separate venv.

Then compares ``ties_yaml`` with mergekit's output tensor by tensor. transformers is needed only here
(``pip install transformers``); mergekit lives in its own venv (``--mergekit-venv``)::

    python benchmarks/bench_merge.py                          # full size (~200M parameters)
    python benchmarks/bench_merge.py --layers 2 --vocab 4000  # a quick small run
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _measure import add_llama_arguments  # noqa: E402

TIME_RE = {"wall": re.compile(r"Elapsed \(wall clock\) time.*: (.+)"),
           "rss_kb": re.compile(r"Maximum resident set size \(kbytes\): (\d+)")}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_llama_arguments(ap)
    ap.add_argument("--workdir", type=Path, default=HERE / "_work")
    ap.add_argument("--mergekit-venv", type=Path, default=Path("/work/venv-mergekit"))
    ap.add_argument("--skip-mergekit", action="store_true")
    ap.add_argument("--only", default="", help="comma-separated contestants to run (default: all)")
    ap.add_argument("--repeat", type=int, default=1, help="runs per contestant (the fastest is reported)")
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--io-floor", nargs=4, metavar=("BASE", "FT1", "FT2", "OUT"), help=argparse.SUPPRESS)
    return ap.parse_args(argv)


def build_models(args: argparse.Namespace) -> tuple[Path, Path, Path]:
    """base/, ft1/, ft2/ under the workdir (reused when the size matches)."""
    import torch
    from safetensors.torch import load_file, save_file
    from transformers import LlamaConfig, LlamaForCausalLM

    tag = f"h{args.hidden}_l{args.layers}_i{args.intermediate}_v{args.vocab}"
    root = args.workdir / tag
    base, ft1, ft2 = root / "base", root / "ft1", root / "ft2"
    if (ft2 / "model.safetensors").is_file():
        return base, ft1, ft2
    config = LlamaConfig(hidden_size=args.hidden, num_hidden_layers=args.layers, intermediate_size=args.intermediate,
                         vocab_size=args.vocab, num_attention_heads=args.heads, num_key_value_heads=args.heads,
                         tie_word_embeddings=False)
    torch.manual_seed(0)
    LlamaForCausalLM(config).save_pretrained(base, safe_serialization=True)
    weights = load_file(str(base / "model.safetensors"))
    for seed, target in ((1, ft1), (2, ft2)):
        shutil.copytree(base, target, dirs_exist_ok=True)
        gen = torch.Generator().manual_seed(seed)
        tuned = {k: v + 0.01 * v.float().std().clamp(min=1e-3) * torch.randn(v.shape, generator=gen)
                 for k, v in weights.items()}
        save_file(tuned, str(target / "model.safetensors"), metadata={"format": "pt"})
    return base, ft1, ft2


def io_floor(base: str, ft1: str, ft2: str, out: str) -> None:
    """Read every tensor of the three inputs into reused buffers; write the base's tensors to ``out``."""
    import torch

    from mergekit_dpt.io import CheckpointWriter, open_checkpoint

    readers = [open_checkpoint(p) for p in (base, ft1, ft2)]
    specs = [readers[0].info(k) for k in readers[0].keys()]
    buffers: dict[tuple[int, torch.dtype], torch.Tensor] = {}
    with CheckpointWriter(out, specs) as writer:
        for spec in specs:
            values = None
            for i, reader in enumerate(readers):
                buf = buffers.get((i, spec.dtype))
                if buf is None or buf.numel() < spec.numel:
                    buf = buffers[(i, spec.dtype)] = torch.empty(spec.numel, dtype=spec.dtype)
                got = reader.get_tensor(spec.name, out=buf)
                values = got if i == 0 else values
            writer.write(spec.name, values)  # type: ignore[arg-type]


def write_yaml(path: Path, base: Path, ft1: Path, ft2: Path) -> None:
    path.write_text(
        "merge_method: ties\n"
        f"base_model: {base}\n"
        "models:\n"
        f"  - model: {ft1}\n    parameters: {{weight: 1.0, density: 0.2}}\n"
        f"  - model: {ft2}\n    parameters: {{weight: 1.0, density: 0.2}}\n"
        "parameters:\n  normalize: true\n"
        "dtype: float32\n"
    )


def timed(cmd: list[str], log: Path) -> dict[str, Any]:
    """Run ``cmd`` under /usr/bin/time -v; wall seconds and peak RSS (MiB)."""
    start = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-v", *cmd], capture_output=True, text=True)
    wall = time.perf_counter() - start
    log.write_text(proc.stdout + "\n" + proc.stderr)
    if proc.returncode != 0:
        raise SystemExit(f"{cmd[0]} failed (exit {proc.returncode}); see {log}\n{proc.stderr[-3000:]}")
    rss = TIME_RE["rss_kb"].search(proc.stderr)
    return {"wall_s": round(wall, 2), "peak_rss_mib": round(int(rss.group(1)) / 1024, 1) if rss else None,
            "command": " ".join(cmd)}


def warm(paths: list[Path]) -> None:
    for folder in paths:
        for f in folder.rglob("*.safetensors"):
            with open(f, "rb") as fh:
                while fh.read(1 << 24):
                    pass


def contestants(args: argparse.Namespace, base: Path, ft1: Path, ft2: Path, out: Path) -> dict[str, list[str]]:
    py = sys.executable
    dpt = [py, "-m", "mergekit_dpt.cli", "merge", "--quiet"]
    inputs = ["--base", str(base), str(ft1), str(ft2)]
    runs = {
        "io_floor": [py, str(Path(__file__).resolve()), "--io-floor", str(base), str(ft1), str(ft2),
                     str(out / "floor.safetensors")],
        "ties": [*dpt, "--method", "ties", "--k", "20", "-p", "scope=tensor", *inputs, "-o", str(out / "ties")],
        "sparse": [*dpt, "--method", "sparse", "--k", "1", *inputs, "-o", str(out / "sparse")],
        "ties_yaml": [*dpt, "--recipe", str(out / "ties.yml"), "-o", str(out / "ties_yaml")],
    }
    if not args.skip_mergekit:
        runs["mergekit"] = [str(args.mergekit_venv / "bin" / "mergekit-yaml"), str(out / "ties.yml"),
                            str(out / "mergekit"), "--no-copy-tokenizer", "--no-write-model-card", "--quiet"]
    wanted = {w for w in args.only.split(",") if w}
    return {k: v for k, v in runs.items() if not wanted or k in wanted}


def compare(ours: Path, theirs: Path, ft: list[Path], base: Path) -> dict[str, Any]:
    """Max |ours - mergekit|; differences > 1e-6 that are not threshold ties are counted separately."""

    from mergekit_dpt.io import open_checkpoint

    a, b = open_checkpoint(ours), open_checkpoint(theirs)
    base_r, fts = open_checkpoint(base), [open_checkpoint(p) for p in ft]
    worst, over, unexplained, total = 0.0, 0, 0, 0
    for key in a.keys():
        x, y = a.get_tensor(key).double(), b.get_tensor(key).double()
        diff = (x - y).abs()
        worst = max(worst, float(diff.max()))
        bad = diff > 1e-6
        total += x.numel()
        if bad.any():
            over += int(bad.sum())
            unexplained += int((bad & ~_at_threshold(key, base_r, fts)).sum())
    return {"max_abs_diff": worst, "elements_over_1e-6": over, "not_at_a_threshold_tie": unexplained,
            "elements": total}


def _at_threshold(key: str, base: Any, fts: list[Any]) -> Any:
    """Coordinates where some task's |delta| equals its per-tensor top-20% threshold (tie-breaking)."""
    import torch

    from mergekit_dpt.select import keep_count

    hit = torch.zeros(base.shape(key), dtype=torch.bool)
    b = base.get_tensor(key).float()
    for ft in fts:
        mag = (ft.get_tensor(key).float() - b).abs()
        k = max(1, keep_count(mag.numel(), 20))
        thr = torch.topk(mag.reshape(-1), k).values.min()
        hit |= mag == thr
    return hit


def machine() -> dict[str, Any]:
    cpu = ""
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": cpu, "cores": os.cpu_count(), "ram_gib": round(mem, 1), "python": platform.python_version(),
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    if args.io_floor:
        io_floor(*args.io_floor)
        return
    base, ft1, ft2 = build_models(args)
    out = args.workdir / "out"
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    write_yaml(out / "ties.yml", base, ft1, ft2)
    warm([base, ft1, ft2])
    results: dict[str, Any] = {"machine": machine(), "size": vars(args) | {"workdir": str(args.workdir)}}
    for name, cmd in contestants(args, base, ft1, ft2, out).items():
        best = None
        for i in range(args.repeat):
            for stale in out.glob(f"{name}*"):
                if stale.name != "ties.yml":
                    shutil.rmtree(stale) if stale.is_dir() else stale.unlink()
            if name == "io_floor":
                (out / "floor.safetensors").unlink(missing_ok=True)
            run = timed(cmd, out / f"{name}.{i}.log")
            best = run if best is None or run["wall_s"] < best["wall_s"] else best
        results[name] = best
        print(f"{name:10s} {best['wall_s']:8.2f} s  {best['peak_rss_mib']:8.1f} MiB", flush=True)
    report(results, out, [ft1, ft2], base)
    if args.json:
        args.json.write_text(json.dumps(results, indent=2, default=str))


def report(results: dict[str, Any], out: Path, fts: list[Path], base: Path) -> None:
    floor = results.get("io_floor", {}).get("wall_s")
    mk = results.get("mergekit")
    for name in ("ties", "sparse", "ties_yaml"):
        if name in results and floor:
            results[name]["x_io_floor"] = round(results[name]["wall_s"] / floor, 2)
        if name in results and mk:
            results[name]["mergekit_speedup"] = round(mk["wall_s"] / results[name]["wall_s"], 2)
    if mk and "ties_yaml" in results:
        results["equality"] = compare(out / "ties_yaml", out / "mergekit", fts, base)
    print(json.dumps({k: v for k, v in results.items() if k not in ("machine", "size")}, indent=2, default=str))


if __name__ == "__main__":
    main()
