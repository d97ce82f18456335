"""Validation-only preset selection (the rule: benchmarks/RESULTS.md, issue 17). Usage: select_preset.py NAME [mode] [lr...]"""
# ruff: noqa: E402, E501, B023  (an experiment script kept as run; see README.md)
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

from mergekit_dpt.motion.checkpoint import load_model
from mergekit_dpt.motion.data import simulator
from mergekit_dpt.study import Reporter, StudyConfig, Workspace, make_spec
from mergekit_dpt.study.merging import Evaluator, Materials, encoder_cosine, merged
from mergekit_dpt.study.stages import finetune_task, pretrain_base

name = sys.argv[1]
mode = sys.argv[2] if len(sys.argv) > 2 else "quick"
lrs = [float(x) for x in sys.argv[3:]] or [1e-3, 3e-4]
pre_epochs = int(os.environ.get("PRE_EPOCHS", "4"))
batch = int(os.environ.get("BATCH", "64"))  # addendum 3: every stage's batch size
if name in CANDIDATES:
    simulator.PRESETS[name] = simulator.CrowdSimConfig(**CANDIDATES[name])
root = Path(f"{OUT}/sel/{name}-{mode}" + (f"-pre{pre_epochs}" if pre_epochs != 4 else "")
            + (f"-bs{batch}" if batch != 64 else ""))
for lr in lrs:
    cfg = StudyConfig.for_mode(mode, sim=name, finetune_lr=lr, dpt_lr=lr, finetune_epochs=3, finetune_patience=2,
                               pretrain_epochs=pre_epochs, batch_size=batch)
    ws = Workspace(cfg, make_spec(cfg), root, Reporter(enabled=True), cache_dir=root / "cache")
    t = time.time()
    base = pretrain_base(ws, root / "pretrained.safetensors")
    plan = finetune_task(ws, base, "plan", root / f"lr{lr:g}" / "plan.safetensors")
    pred = finetune_task(ws, base, "pred", root / f"lr{lr:g}" / "pred.safetensors")
    mats = Materials(base, plan, pred, False)
    ev = Evaluator(base, lambda m: ws.evaluate(m, "val"))
    rows = {"pretrained": ws.evaluate(load_model(base), "val"), "plan": ws.evaluate(load_model(plan), "val"),
            "pred": ws.evaluate(load_model(pred), "val"), "TA": ev(merged("task_arithmetic", mats, lam=1.0))}
    g_plan = 1 - rows["plan"].plan_ade / rows["pretrained"].plan_ade
    g_pred = 1 - rows["pred"].pred_ade / rows["pretrained"].pred_ade
    interf = rows["TA"].plan_ade > rows["plan"].plan_ade and rows["TA"].pred_ade > rows["pred"].pred_ade
    out = {"name": name, "mode": mode, "lr": lr, "pretrain_epochs": pre_epochs, "batch_size": batch, "seconds": time.time() - t, "g_plan": g_plan, "g_pred": g_pred,
           "interference": interf, "encoder_cos": encoder_cosine(mats), "kept": dict(ws.notes),
           "val": {k: {"plan_ade": v.plan_ade, "pred_ade": v.pred_ade} for k, v in rows.items()}}
    print(json.dumps(out), flush=True)
    with open(OUT / "selection.jsonl", "a") as f:
        f.write(json.dumps(out) + "\n")
