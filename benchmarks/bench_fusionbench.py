"""FusionBench 0.2.33's TIES, as ``TiesMergingAlgorithm.run`` calls it, on safetensors checkpoints.

Run by ``bench_merge.py`` with the Python of a FusionBench venv (torch pinned to the version ours
uses); it never imports ``mergekit_dpt``. The steps are those of ``TiesMergingAlgorithm.run``:
flatten each state dict with ``state_dict_to_vector``, stack the fine-tunes, subtract the flat
pretrained vector, ``ties_merging(tv_flat_checks, reset_thresh=K, merge_func=...)``, add
``scaling_factor`` times the result to the pretrained vector, and ``vector_to_state_dict`` it back.
The model pool (loading ``nn.Module`` objects) is replaced by reading the safetensors files, so the
time is the merge's, not a model class's::

    /tmp/fb-venv/bin/python benchmarks/bench_fusionbench.py OUT BASE FT1 FT2 --k 20 --merge-func mean
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path


def load(path: Path) -> dict:
    from safetensors.torch import load_file

    files = sorted(path.glob("*.safetensors")) if path.is_dir() else [path]
    out: dict = {}
    for f in files:
        out.update(load_file(str(f)))
    return dict(sorted(out.items()))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", type=Path)
    ap.add_argument("base", type=Path)
    ap.add_argument("finetuned", type=Path, nargs="+")
    ap.add_argument("--k", type=float, default=20.0, help="reset_thresh: percent kept per task")
    ap.add_argument("--merge-func", choices=["sum", "mean", "max"], default="mean")
    ap.add_argument("--scaling-factor", type=float, default=1.0)
    args = ap.parse_args()
    start = time.perf_counter()
    import torch
    from fusion_bench.method.ties_merging.ties_merging_utils import (
        state_dict_to_vector,
        ties_merging,
        vector_to_state_dict,
    )
    from safetensors.torch import save_file

    imported = time.perf_counter()
    with torch.no_grad():
        ptm_check = load(args.base)
        ft_checks = [load(p) for p in args.finetuned]
        flat_ft = torch.vstack([state_dict_to_vector(check, []) for check in ft_checks])
        flat_ptm = state_dict_to_vector(ptm_check, [])
        tv_flat_checks = flat_ft - flat_ptm
        merged_tv = ties_merging(tv_flat_checks, reset_thresh=args.k, merge_func=args.merge_func)
        merged_check = flat_ptm + args.scaling_factor * merged_tv
        state_dict = vector_to_state_dict(merged_check, ptm_check, remove_keys=[])
    save_file({k: v.contiguous() for k, v in state_dict.items()}, str(args.out), metadata={"format": "pt"})
    with open(args.out, "rb+") as f:
        os.fsync(f.fileno())
    end = time.perf_counter()
    print(json.dumps({"import_s": round(imported - start, 3), "merge_s": round(end - imported, 3)}))


if __name__ == "__main__":
    main()
