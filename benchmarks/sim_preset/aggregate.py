"""Aggregate the 3-seed test runs of the chosen preset. Usage: aggregate.py RUN_FOLDER"""
# ruff: noqa: E501  (an experiment script kept as run; see README.md)
import json
import statistics
import sys
from pathlib import Path

from mergekit_dpt.study import StudyResult, aggregate
from mergekit_dpt.study.claims import claim_c
from mergekit_dpt.study.results import METRICS
from mergekit_dpt.study.story import closing_lines
from mergekit_dpt.study.tradeoff import tradeoff_figure

root = Path(sys.argv[1])
runs = [StudyResult.from_json(json.loads(p.read_text())) for p in sorted(root.glob("result_seed*.json"))]
rows = aggregate(runs)
by = {r.name: r for r in rows}
print(f"{len(runs)} seeds:", [r.seed for r in runs])
print("| method | " + " | ".join(METRICS) + " |")
print("|---|" + "---|" * len(METRICS))
for r in rows:
    cells = [f"{r.mean[m]:.4f} ± {r.std[m]:.4f}" if r.std else f"{r.mean[m]:.4f}" for m in METRICS]
    print(f"| {r.name} | " + " | ".join(cells) + " |")
def per_seed(name, m):
    return [x.method(name).metrics[m] for x in runs]


pre_plan, ft_plan = per_seed("Pretrained (joint)", "plan_ade"), per_seed("Plan fine-tune", "plan_ade")
pre_pred, ft_pred = per_seed("Pretrained (joint)", "pred_ade"), per_seed("Pred fine-tune", "pred_ade")
g_plan = [100 * (1 - b / a) for a, b in zip(pre_plan, ft_plan)]
g_pred = [100 * (1 - b / a) for a, b in zip(pre_pred, ft_pred)]
print("g_plan per seed %", [round(g, 2) for g in g_plan], "g_pred per seed %", [round(g, 2) for g in g_pred])
ta_plan, ta_pred = per_seed("Task Arithmetic", "plan_ade"), per_seed("Task Arithmetic", "pred_ade")
print("TA interferes per seed", [a > b and c > d for a, b, c, d in zip(ta_plan, ft_plan, ta_pred, ft_pred)])
cos = [x.extras["encoder_cosine"]["plain"] for x in runs]
cosd = [x.extras["encoder_cosine"]["dpt"] for x in runs]
print("encoder cosine plain", [round(c, 4) for c in cos], "mean", round(statistics.fmean(cos), 4), "dpt", [round(c, 4) for c in cosd])
print("kept", [x.extras["kept"] for x in runs])
c = claim_c(by)
print("claim c:", c.verdict, "-", c.evidence)
for line in closing_lines(rows, statistics.fmean(cos)):
    print("-", line)
tradeoff_figure(rows, root / "tradeoff.png", f"simulator 'robot' preset, quick size, {len(runs)} seeds")
print("wall", [round(x.wall_seconds) for x in runs], "timings", runs[0].timings)
