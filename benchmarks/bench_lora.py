"""LoRA adapters as task vectors vs dense task vectors of the same Llama (issue 12, section 4).

Builds a base LlamaForCausalLM (default: the 220M model of bench_merge.py), two dense fine-tunes
(base + full-rank noise) and two rank-16 PEFT adapters on every attention and MLP projection (made by
``peft.get_peft_model`` with non-zero B), then measures side by side, each in a fresh subprocess
(wall time, peak RSS), interleaved over ``--repeats``:

- ``analyze`` (K = 1,10,25,50) of the two adapters (``--base``) vs of their deltas written as dense
  task-vector files (the same values) and vs of the two dense fine-tunes (``--base``);
- ``merge --method ties`` (k = 20) of the two fine-tunes vs of the two adapters, full model written;
- ``extract --to-lora 16`` of one dense fine-tune (randomized SVD), with its relative error, and for
  three of its tensors the randomized error next to the exact Eckart-Young optimum (not timed).

Everything runs through the ``dptmerge`` CLI except ``extract --to-lora``, which runs the function
behind it (``mergekit_dpt.taskvector.extract.extract_lora``) to print its report as JSON.

    python benchmarks/bench_lora.py --repeats 2
    python benchmarks/bench_lora.py --hidden 512 --layers 4 --intermediate 1408 --vocab 8000   # small
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _measure import add_llama_arguments, machine, python_cmd, run_measured

HERE = Path(__file__).resolve().parent
TARGETS = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]

BUILD = r"""
import json, shutil, torch, warnings
from pathlib import Path
from safetensors.torch import load_file, save_file
from transformers import LlamaConfig, LlamaForCausalLM
from peft import LoraConfig, get_peft_model
root, a = Path({root!r}), {args!r}
config = LlamaConfig(hidden_size=a["hidden"], num_hidden_layers=a["layers"], intermediate_size=a["intermediate"],
                     vocab_size=a["vocab"], num_attention_heads=a["heads"], num_key_value_heads=a["heads"],
                     tie_word_embeddings=False)
torch.manual_seed(0)
LlamaForCausalLM(config).save_pretrained(root / "base", safe_serialization=True)
weights = load_file(str(root / "base" / "model.safetensors"))
for seed in (1, 2):
    target = root / f"ft{{seed}}"
    shutil.copytree(root / "base", target, dirs_exist_ok=True)
    gen = torch.Generator().manual_seed(seed)
    save_file({{k: v + 0.01 * v.float().std().clamp(min=1e-3) * torch.randn(v.shape, generator=gen)
               for k, v in weights.items()}}, str(target / "model.safetensors"), metadata={{"format": "pt"}})
    torch.manual_seed(seed)
    model = get_peft_model(LlamaForCausalLM.from_pretrained(root / "base"),
                           LoraConfig(r=a["rank"], lora_alpha=a["rank"], target_modules={targets!r},
                                      init_lora_weights=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        model.save_pretrained(root / f"lora{{seed}}")
"""

EXTRACT = r"""
import json
from mergekit_dpt.taskvector.extract import extract_lora
report = extract_lora({base!r}, {ft!r}, {out!r}, {rank}, overwrite=True)
lora = sorted(report.routed("lora"), key=lambda t: t.name)
print(json.dumps({{"total_error": report.total_error, "adapter_params": report.adapter_params,
                  "sample": [[t.name, t.error] for t in lora[:: max(1, len(lora) // 3)][:3]]}}))
"""

EXACT = r"""
import json, torch
from mergekit_dpt.io import open_checkpoint
sample, rank = {sample!r}, {rank}
rows = []
with open_checkpoint({base!r}) as base, open_checkpoint({ft!r}) as ft:
    for name, error in sample:
        s = torch.linalg.svdvals((ft.get_tensor(name).double() - base.get_tensor(name).double()))
        optimum = float((s[rank:] ** 2).sum().sqrt() / (s ** 2).sum().sqrt())
        rows.append({{"tensor": name, "randomized": error, "exact_optimum": optimum, "ratio": error / optimum}})
print(json.dumps(rows))
"""

def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_llama_arguments(ap)
    ap.add_argument("--rank", type=int, default=16)
    ap.add_argument("--repeats", type=int, default=1, help="interleaved runs per contestant (the median is reported)")
    ap.add_argument("--workdir", type=Path, default=HERE / "_work")
    ap.add_argument("--json", type=Path, help="write the results as JSON here")
    ap.add_argument("--only", help="comma-separated contestants to run (e.g. analyze_tau,analyze_lora); "
                                   "ratios are printed for the pairs that ran")
    return ap.parse_args(argv)


def build(args: argparse.Namespace) -> Path:
    sizes = {k: getattr(args, k) for k in ("hidden", "layers", "intermediate", "vocab", "heads", "rank")}
    root = args.workdir / ("lora_" + "_".join(f"{k[0]}{v}" for k, v in sizes.items()))
    if not (root / "lora2" / "adapter_model.safetensors").is_file():
        root.mkdir(parents=True, exist_ok=True)
        run_measured(python_cmd(BUILD.format(root=str(root), args=sizes, targets=TARGETS)))
    return root


def cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "mergekit_dpt.cli", *args]


def prepare(root: Path) -> None:
    """The adapters' own deltas as dense task-vector files (the "dense task vectors of the same model")."""
    for i in (1, 2):
        if not (root / f"tau{i}.safetensors").is_file():
            run_measured(cli("extract", "--base", str(root / "base"), str(root / f"lora{i}"), "-o",
                             str(root / f"tau{i}.safetensors"), "-q"))


def commands(root: Path, rank: int) -> dict[str, list[str]]:
    base, k = str(root / "base"), ("--k", "1,10,25,50", "--json")
    ft, lora = [str(root / "ft1"), str(root / "ft2")], [str(root / "lora1"), str(root / "lora2")]
    tau = [str(root / "tau1.safetensors"), str(root / "tau2.safetensors")]
    merge = ("merge", "--method", "ties", "--k", "20", "--base", base, "-q", "--overwrite", "-o")
    return {
        "analyze_tau": cli("analyze", *tau, *k),
        "analyze_dense": cli("analyze", "--base", base, *ft, *k),
        "analyze_lora": cli("analyze", "--base", base, *lora, *k),
        "merge_dense": cli(*merge, str(root / "merged_dense"), *ft),
        "merge_lora": cli(*merge, str(root / "merged_lora"), *lora),
        "extract_lora": python_cmd(EXTRACT.format(base=base, ft=ft[0], out=str(root / "extracted"), rank=rank)),
    }


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    root = build(args)
    prepare(root)
    cmds = commands(root, args.rank)
    if args.only:
        unknown = sorted(set(args.only.split(",")) - set(cmds))
        if unknown:
            raise SystemExit(f"--only: unknown contestants {unknown}; choose from {sorted(cmds)}")
        cmds = {name: cmd for name, cmd in cmds.items() if name in args.only.split(",")}
    runs: dict[str, list[Any]] = {name: [] for name in cmds}
    for _ in range(args.repeats):
        for name, cmd in cmds.items():
            runs[name].append(run_measured(cmd))
    result: dict[str, Any] = {"machine": machine(), "sizes": vars(args) | {"workdir": str(args.workdir)}}
    for name, done in runs.items():
        result[name] = {"wall_s": statistics.median(r.wall_s for r in done),
                        "peak_rss_mib": max(r.peak_rss_mib for r in done)}
    if "extract_lora" in result:
        result["extract_lora"].update(json.loads(runs["extract_lora"][-1].stdout.strip().splitlines()[-1]))
        exact = EXACT.format(sample=result["extract_lora"].pop("sample"), rank=args.rank, base=str(root / "base"),
                             ft=str(root / "ft1"))
        result["extract_lora"]["randomized_vs_exact"] = json.loads(run_measured(python_cmd(exact)).stdout)
    pairs = [("analyze_lora", "analyze_tau"), ("analyze_lora", "analyze_dense"), ("merge_lora", "merge_dense"),
             ("extract_lora", "merge_dense")]
    result["ratios"] = {f"{a} / {b}": result[a]["wall_s"] / result[b]["wall_s"] for a, b in pairs
                        if a in result and b in result}
    text = json.dumps(result, indent=2, default=str)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")


if __name__ == "__main__":
    main()
