"""3-seed test-split study of the chosen preset. Usage: run_preset.py SIM LR SEED [base]"""
# ruff: noqa: E402  (an experiment script kept as run; see README.md)
import json
import os
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
OUT = Path(os.environ.get("SIM_PRESET_OUT", HERE.parents[1] / "benchmarks" / "_work" / "sim_preset"))
import torch

torch.set_num_threads(1)
from candidates import CANDIDATES

from mergekit_dpt.motion.data import simulator
from mergekit_dpt.study import Reporter, StudyConfig, Workspace, make_spec, run_study

sim, lr, seed = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
base = Path(sys.argv[4]) if len(sys.argv) > 4 else None
if sim in CANDIDATES:
    simulator.PRESETS[sim] = simulator.CrowdSimConfig(**CANDIDATES[sim])
cfg = StudyConfig.for_mode("quick", sim=sim, finetune_lr=lr, dpt_lr=lr, seed=seed)
root = Path(f"{OUT}/final/{sim}-lr{lr:g}")
ws = Workspace(cfg, make_spec(cfg), root, Reporter(enabled=True), cache_dir=root / "cache")
t = time.time()
result = run_study(ws, base)
(root / f"result_seed{seed}.json").write_text(json.dumps(result.to_json(), indent=1, default=str))
print("done", seed, time.time() - t)
