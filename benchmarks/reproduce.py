"""Reproduce the DPT paper's study on real data (ETH/UCY): tables, sweeps, figures and the claims.

    python benchmarks/reproduce.py --data eth_ucy:../shared/data/eth_ucy --folds eth,hotel,univ,zara1 --seeds 3

Per fold: one joint pretraining (seed 0, shared by the seeds), then for every seed the whole pipeline of
``dptmerge demo`` (fine-tunes, DPT, merges with and without DPT, JR, Ensemble, PCGrad, CAGrad); the
seeds vary the fine-tunes, DPT, joint training and JR (shuffling, rotations, dropout, token masking).
On the sweep folds (seed 0): allocation ratios, growth:frozen, forced overlap, the K sweep with
``--k auto``, "Both Merged", and the investigations (pretraining objective, DPT learning rate, merge
and analysis scope; with ``--capacity PRESET`` Table 2 for a bigger model, with ``--long F`` Table 2
with F times the fine-tune and DPT epochs). ``--data synthetic`` runs the same on the simulator (the
"fold" is only a name). Writes ``<name>.md``, ``<name>.json`` and PNGs to ``--out``; checkpoints and
caches stay in ``--work`` (rerunning continues from what is there, so a finished run only re-renders).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import torch

from mergekit_dpt.study import MethodResult, Reporter, StudyConfig, StudyResult, Workspace, make_spec, run_study
from mergekit_dpt.study import claims as cl
from mergekit_dpt.study import figures as fig
from mergekit_dpt.study import report as rp
from mergekit_dpt.study import sweeps as sw
from mergekit_dpt.study.merging import Evaluator, Materials, merged
from mergekit_dpt.study.render import markdown_grid, overlap_lines
from mergekit_dpt.study.run import TABLE1, TABLE2
from mergekit_dpt.study.stages import pretrain_base

ROOT = Path(__file__).resolve().parent
HIGH_K = 40.0  # the DPT sweeps are also merged at this K (the largest of the paper's K sweep): at the headline
#   K = 1% a merge of short fine-tunes stays within 0.1% of the pretrained model, so nothing could show


def sweep_ks(cfg: StudyConfig) -> list[float]:
    return sorted({cfg.sm_k, HIGH_K})


HIGH_SUFFIX = f" (K={HIGH_K:g}%)"
TABLE2_HIGH = ("Task Arithmetic", "DPT + TA", "TIES", "DPT + TIES", f"Sparse Merging{HIGH_SUFFIX}",
               f"DPT + SM{HIGH_SUFFIX}")


def parse_args() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="eth_ucy:PATH, or synthetic (the simulator; --folds names it)")
    p.add_argument("--folds", default="eth,hotel,univ,zara1")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--sweep-folds", default="hotel", help="folds that get the sweeps and investigations")
    p.add_argument("--config", default="tiny", help="model preset: tiny, small or paper")
    p.add_argument("--stride", type=int, default=None, help="train/val window stride (default: the mode's, 4)")
    p.add_argument("--test-strides", default="univ=4", help="FOLD=N: evaluate every N-th test sample of a fold")
    p.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE", help="override a StudyConfig field")
    p.add_argument("--capacity", default=None, help="also run Table 2 with this preset on the sweep fold (e.g. small)")
    p.add_argument("--long-seeds", default="0", metavar="S,S,...", help="seeds of the --long runs (default: 0)")
    p.add_argument("--long", type=int, default=0, metavar="F",
                   help="also run Table 2 on the sweep fold with F times the fine-tune and DPT epochs")
    p.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--jobs", type=int, default=1,
                   help="worker processes for the stages that need only the pretrained model (same results)")
    p.add_argument("--out", type=Path, default=ROOT / "results")
    p.add_argument("--work", type=Path, default=ROOT / "_work" / "reproduce")
    p.add_argument("--name", default="eth_ucy", help="stem of the output files")
    return p.parse_args()


def build_config(args: argparse.Namespace) -> StudyConfig:
    changes: dict[str, Any] = {"model": args.config, "data": args.data}
    if args.stride:
        changes["stride"] = args.stride
    for item in args.set:
        key, _, value = item.partition("=")
        changes[key] = _value(value)
    return StudyConfig.for_mode("default" if args.data == "synthetic" else "eth_ucy", **changes)


def _value(text: str) -> Any:
    """A JSON value (number, list, null, ...) or else the string itself (``25:75``, ``paper``)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def workspace(cfg: StudyConfig, fold: str, args: argparse.Namespace, reporter: Reporter) -> Workspace:
    strides = dict(item.split("=") for item in args.test_strides.split(",") if item)
    if fold in strides:
        cfg = cfg.with_changes(test_stride=int(strides[fold]))
    return Workspace(cfg, make_spec(cfg, fold), args.work / cfg.model / fold, reporter, device=args.device,
                     cache_dir=args.work / "cache")


def cached_json(path: Path, key: dict[str, Any], compute: Any) -> Any:
    """``compute()`` unless ``path`` holds a result made with the same ``key``."""
    if path.is_file():
        saved = json.loads(path.read_text())
        if saved.get("key") == key:
            return saved["value"]
    value = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"key": key, "value": value}, default=str) + "\n")
    return value


def main_study(ws: Workspace, seeds: int, jobs: int = 1) -> list[StudyResult]:
    base = pretrain_base(ws, ws.work / "pretrained.safetensors")
    runs = []
    for seed in range(seeds):
        seeded = Workspace(ws.cfg.with_changes(seed=seed), ws.spec, ws.work, ws.reporter, ws.device, ws.cache_dir)
        key = {"cfg": seeded.cfg.to_dict(), "spec": ws.spec.to_dict()}
        raw = cached_json(ws.work / f"seed{seed}" / "result.json", key,
                          lambda s=seeded: run_study(s, base, jobs=jobs).to_json())
        run = StudyResult.from_json(raw)
        extra = cached_json(ws.work / f"seed{seed}" / "high_k.json", {**key, "k": HIGH_K},
                            lambda s=seeded: high_k_rows(s, base))
        run.methods += [MethodResult(**m) for m in extra]
        runs.append(run)
    return runs


def seed_materials(work: Path, seed: int = 0, base: Path | None = None) -> tuple[Materials, Materials]:
    """The plain fine-tunes (against ``base``, default the work folder's pretrained model) and the DPT
    materials that :func:`run_study` left in ``work/seed<seed>``."""
    seed_dir = work / f"seed{seed}"
    base = base or work / "pretrained.safetensors"
    plain = Materials(base, seed_dir / "plan.safetensors", seed_dir / "pred.safetensors", False)
    return plain, Materials.from_dpt(seed_dir / "dpt")


def high_k_rows(ws: Workspace, base: Path) -> list[dict[str, Any]]:
    """Sparse Merging and DPT + SM of one seed's materials at K = HIGH_K (rows named "... (K=40%)")."""
    plain, dpt = seed_materials(ws.work, ws.cfg.seed, base)
    ev = Evaluator(base, ws.evaluate, ws.device)
    rows = []
    for name, materials in (("Sparse Merging", plain), ("DPT + SM", dpt)):
        metrics = ev(merged("sparse", materials, k=HIGH_K)).to_dict()
        rows.append(MethodResult(f"{name}{HIGH_SUFFIX}", "method", materials.dpt, metrics,
                                 {"method": "sparse", "k": HIGH_K}).__dict__)
    return rows


def sweeps(ws: Workspace) -> dict[str, Any]:
    plain, dpt = seed_materials(ws.work)
    base = plain.base
    key = {"cfg": ws.cfg.to_dict(), "spec": ws.spec.to_dict()}
    ks = sweep_ks(ws.cfg)
    out: dict[str, Any] = {"ks": ks}
    for name in ("allocation", "growth", "forced_overlap"):
        out[name] = cached_json(ws.work / "sweeps" / f"{name}.json", {**key, "ks": ks},
                                lambda n=name: sw.dpt_sweep(ws, base, n, ks=ks))
    out["k"] = cached_json(ws.work / "sweeps" / "k.json", key, lambda: sw.k_sweep(ws, plain, dpt))
    out["both_plain"] = cached_json(ws.work / "sweeps" / "both_plain.json", key, lambda: sw.both_merged(ws, plain))
    out["both_dpt"] = cached_json(ws.work / "sweeps" / "both_dpt.json", key, lambda: sw.both_merged(ws, dpt))
    return out


def investigations(ws: Workspace, args: argparse.Namespace, capacity: bool) -> dict[str, Any]:
    """Pretraining objective, DPT learning rate, merge and analysis scope; or (``capacity``) Table 2 for
    ``--capacity`` and ``--long`` (these run last: they are the most expensive and the most expendable)."""
    if capacity:
        out = {}
        if args.capacity:
            cfg = ws.cfg.with_changes(model=args.capacity, pretrain_epochs=4, finetune_epochs=2, dpt_epochs=2)
            out["capacity"] = table2(ws, cfg, args.work / args.capacity / ws.work.name, None, "capacity.json")
        if args.long > 1:
            cfg = ws.cfg.with_changes(finetune_epochs=args.long * ws.cfg.finetune_epochs,
                                      dpt_epochs=args.long * ws.cfg.dpt_epochs)
            base = ws.work / "pretrained.safetensors"
            seeds = [int(x) for x in args.long_seeds.split(",") if x]
            out["long"] = [table2(ws, cfg.with_changes(seed=seed), ws.work / f"long{args.long}", base,
                                  "table2.json" if seed == 0 else f"table2_seed{seed}.json") for seed in seeds]
        return out
    key = {"cfg": ws.cfg.to_dict(), "spec": ws.spec.to_dict()}
    return {
        "pretraining": cached_json(ws.work / "investigate" / "pretraining.json", key, lambda: pretraining(ws)),
        "dpt_lr": cached_json(ws.work / "investigate" / "dpt_lr.json", {**key, "ks": sweep_ks(ws.cfg)},
                              lambda: sw.dpt_sweep(ws, ws.work / "pretrained.safetensors", "dpt_lr",
                                                   [ws.cfg.dpt_lr / 3, ws.cfg.dpt_lr, ws.cfg.dpt_lr * 3],
                                                   ks=sweep_ks(ws.cfg))),
        "merge_scope": cached_json(ws.work / "investigate" / "merge_scope.json", key, lambda: merge_scope(ws)),
        "analysis_scope": cached_json(ws.work / "investigate" / "analysis_scope.json", key,
                                      lambda: analysis_scope(ws)),
        "mass": cached_json(ws.work / "investigate" / "mass.json", key, lambda: task_vector_mass(ws)),
    }


def alignment(ws: Workspace, seeds: int) -> list[dict[str, float]]:
    """Per seed: the cosine of the plain plan and pred task vectors over the shared encoder, and their norms
    (random directions in this many dimensions would give a cosine of about 0)."""
    from mergekit_dpt.analysis import analyze
    from mergekit_dpt.motion.dpt_stage import ENCODER_SCOPE

    out = []
    for seed in range(seeds):
        plain, _ = seed_materials(ws.work, seed)
        report = analyze(plain.base, [plain.plan, plain.pred], names=["plan", "pred"], k=[50.0],
                         include=ENCODER_SCOPE)
        out.append({"cosine": report.cosine[0][1], "plan_norm": report.norms["plan"],
                    "pred_norm": report.norms["pred"], "coordinates": report.num_params})
    return out


def task_vector_mass(ws: Workspace) -> dict[str, list[tuple[float, float]]]:
    """The share of each seed-0 task vector's squared norm that its top-K% coordinates (whole model) hold:
    how much of a fine-tune Sparse Merging at K keeps."""
    from mergekit_dpt.taskvector import TaskVector

    out = {}
    for label, materials in zip(("plain", "DPT"), seed_materials(ws.work)):
        for task in ("plan", "pred"):
            tau = TaskVector.from_checkpoints(materials.base, materials.task(task))
            flat = torch.cat([tau[k].detach().abs().flatten().double() for k in tau.keys()])
            energy = torch.sort(flat * flat, descending=True).values.cumsum(0)
            out[f"{label} {task}"] = [(k, float(energy[max(1, round(k / 100 * len(flat))) - 1] / energy[-1]))
                                      for k in ws.cfg.analysis_k]
    return out


def table2(ws: Workspace, cfg: StudyConfig, work: Path, base: Path | None, name: str) -> Any:
    """Table 2 (no JR / PCGrad / CAGrad) for another config, in its own work folder."""
    other = Workspace(cfg, ws.spec, work, ws.reporter, ws.device, ws.cache_dir)
    key = {"cfg": cfg.to_dict(), "spec": ws.spec.to_dict()}
    raw = cached_json(work / name, key, lambda: run_study(other, base, baselines=False).to_json())
    extra = cached_json(work / f"seed{cfg.seed}" / "high_k.json", {**key, "k": HIGH_K},
                        lambda: high_k_rows(other, base or work / "pretrained.safetensors"))
    return {**raw, "methods": raw["methods"] + extra}


def analysis_scope(ws: Workspace) -> dict[str, Any]:
    """Overlap(K) over the shared encoder only (the decoders are task-specific and never conflict)."""
    from mergekit_dpt.analysis import analyze
    from mergekit_dpt.motion.dpt_stage import ENCODER_SCOPE

    plain, dpt = seed_materials(ws.work)
    ks = list(ws.cfg.analysis_k)
    return {f"{name}, encoder only": analyze(m.base, [m.plan, m.pred], names=["plan", "pred"], k=ks,
                                             include=ENCODER_SCOPE).to_json()
            for name, m in (("plain", plain), ("dpt", dpt))}


def pretraining(ws: Workspace) -> list[dict[str, Any]]:
    """The pretrained model's test metrics under three forecaster objectives (the CLI default first)."""
    from mergekit_dpt.motion.checkpoint import load_model
    from mergekit_dpt.motion.metrics import constant_velocity, evaluate

    variants: dict[str, dict[str, Any]] = {
        "paper, lambda_f 0.1 (CLI default)": {"forecaster_term": "paper", "forecaster_lambda": None},
        "paper, lambda_f 0.01": {"forecaster_term": "paper", "forecaster_lambda": 0.01},
        "none (pure ADE)": {"forecaster_term": "none", "forecaster_lambda": None},
    }
    rows = [{"setting": "constant velocity", "metrics": evaluate(constant_velocity, ws.loader("test")).to_dict()}]
    for label, change in variants.items():
        cfg = ws.cfg.with_changes(**change)
        same = all(getattr(ws.cfg, k) == v for k, v in change.items())
        path = ws.work / ("pretrained.safetensors" if same else f"pretrain-{change['forecaster_term']}-"
                          f"{change['forecaster_lambda']}.safetensors")
        variant = Workspace(cfg, ws.spec, ws.work, ws.reporter, ws.device, ws.cache_dir)
        model = load_model(pretrain_base(variant, path), ws.device)
        rows.append({"setting": label, "metrics": ws.evaluate(model).to_dict(),
                     "val": ws.evaluate(model, "val").to_dict()})
    return rows


def merge_scope(ws: Workspace) -> list[dict[str, Any]]:
    """Sparse Merging with the top-K over the whole model (the paper) or per tensor."""
    plain, dpt = seed_materials(ws.work)
    ev = Evaluator(plain.base, ws.evaluate, ws.device)
    reference = ev(ev.base_state)
    rows = []
    for scope in ("global", "tensor"):
        for name, materials in (("plain", plain), ("DPT", dpt)):
            state = merged("sparse", materials, k=ws.cfg.sm_k, scope=scope)
            rows.append(sw.row(f"{name}, {scope} top-K", ev(state), reference))
    return rows


def _runs(doc: dict[str, Any]) -> dict[str, list[StudyResult]]:
    """The main study's results per fold."""
    return {fold: [StudyResult.from_json(r) for r in rs] for fold, rs in doc["runs"].items()}


def _results(raw: dict[str, Any] | list[dict[str, Any]]) -> list[StudyResult]:
    """An investigation's Table-2 runs (one result, or a list of them over seeds)."""
    return [StudyResult.from_json(r) for r in (raw if isinstance(raw, list) else [raw])]


def _long_claims(doc: dict[str, Any]) -> dict[str, cl.Claim]:
    """Claim (c) on the longer-training runs of the sweep folds (both K)."""
    out = {}
    for fold, inv in doc["investigations"].items():
        if "long" not in inv:
            continue
        others = _results(inv["long"])
        rows = {r.name: r for r in rp.aggregate(others)}
        label = f"{fold}, {others[0].config['finetune_epochs']} epochs, {len(others)} seed(s)"
        out[f"{label}, K={doc['config']['sm_k']:g}%"] = cl.claim_c(rows)
        out[f"{label}, K={HIGH_K:g}%"] = cl.claim_c(rows, HIGH_SUFFIX)
    return out


def all_claims(doc: dict[str, Any]) -> list[cl.Claim]:
    """The claims per fold (a)-(d), on the sweep folds (e), (f), auto K and auto allocation."""
    runs = _runs(doc)
    rows = {f: {r.name: r for r in rp.aggregate(rs)} for f, rs in runs.items()}
    per = {
        "a": {f: cl.claim_a([r.overlap["plain"] for r in rs]) for f, rs in runs.items()},
        "b": {f: cl.claim_b(rows[f], [r.overlap["dpt"] for r in rs], [r.overlap["dpt_count_zeros"] for r in rs])
              for f, rs in runs.items()},
        "c": {**{f"{f}, K={doc['config']['sm_k']:g}%": cl.claim_c(rows[f]) for f in runs},
              **{f"{f}, K={HIGH_K:g}%": cl.claim_c(rows[f], HIGH_SUFFIX) for f in runs
                 if f"DPT + SM{HIGH_SUFFIX}" in rows[f]}, **_long_claims(doc)},
        "d": {f: cl.claim_d(rows[f]) for f in runs},
    }
    sweeps, k0 = doc["sweeps"], doc["config"]["sm_k"]
    at = [(f, s, k) for f, s in sweeps.items() for k in s.get("ks", [k0])]
    per["e"] = {f"{f}, K={k:g}%": cl.claim_e(sw.at_k(s["forced_overlap"], k, k0)) for f, s, k in at}
    per["f"] = {f"{f}, K={k:g}%": cl.claim_f(sw.at_k(s["allocation"], k, k0), s["both_plain"]) for f, s, k in at}
    per["auto_k"] = {f: cl.claim_auto("auto_k", "--k auto matches or beats the best hand-picked K (DPT + SM)",
                                      s["k"]["dpt"]["rows"], {**s["k"]["dpt"]["auto"]["test"],
                                                              "pick": f"K={s['k']['dpt']['auto']['best']:g}%"}, 1.0)
                     for f, s in sweeps.items()}
    per["auto_allocation"] = {
        f"{f}, K={k:g}%": cl.claim_auto("auto_allocation", "--allocation auto matches or beats the best hand-picked "
                                        "ratio (DPT + SM)", rows, _auto_row(rows), "50:50")
        for f, s, k in at for rows in [sw.at_k(s["allocation"], k, k0)]}
    return [rp.combine(key, next(iter(v.values())).statement, v) for key, v in per.items() if v]


def _auto_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    row = next(r for r in rows if r["setting"] == "auto")
    shares = row.get("shares") or {}
    return {**row, "pick": f"shares {shares.get('plan', 0):.2f}:{shares.get('pred', 0):.2f}"}


def draw(doc: dict[str, Any], out: Path) -> list[str]:
    runs = _runs(doc)
    curves = {}
    for fold, rs in runs.items():
        curves[f"{fold}, no DPT"] = cl.mean_curve([r.overlap["plain"] for r in rs])
        curves[f"{fold}, DPT"] = cl.mean_curve([r.overlap["dpt"] for r in rs])
    jobs: dict[str, Any] = {"overlap.png": lambda p: fig.curves_figure({"Overlap(K), mean over seeds": curves}, p,
                                                                        xlabel="K (%)", ylabel="Overlap(K) (%)")}
    from mergekit_dpt.study.tradeoff import tradeoff_figure

    for fold, rs in runs.items():
        jobs[f"tradeoff_{fold}.png"] = lambda p, f=fold, rs=rs: tradeoff_figure(
            rp.aggregate(rs), p, f"ETH/UCY {f}, {len(rs)} seed(s)")
    for fold in doc["sweeps"]:
        first = runs[fold][0]
        jobs[f"groups_{fold}.png"] = lambda p, r=first: fig.groups_figure(r.overlap, r.config["group_k"], p)
        jobs[f"mask_evolution_{fold}.png"] = lambda p, r=first: fig.mask_evolution_figure(r.dpt["mask_evolution"], p)
        s = doc["sweeps"][fold]
        jobs[f"k_sweep_{fold}.png"] = lambda p, s=s: fig.curves_figure(
            {f"Sparse Merging, {t} ADE": {n: [(r["setting"], r["metrics"][f"{t}_ade"]) for r in s["k"][n]["rows"]]
                                          for n in ("plain", "dpt")} for t in ("plan", "pred")},
            p, xlabel="K (%)", ylabel="ADE (m)")
        jobs[f"both_merged_{fold}.png"] = lambda p, s=s: fig.curves_figure(
            both_panels(s), p, xlabel="K of the target (%)", ylabel="1 / ADE of the target")
    written, message = fig.write_figures(jobs, out)
    return [p.name for p in written] if message is None else [message]


def both_panels(s: dict[str, Any]) -> dict[str, dict[str, list[tuple[float, float]]]]:
    panels = {}
    for t in ("plan", "pred"):
        curves = {}
        for name in ("plain", "dpt"):
            rows = s[f"both_{name}"][t]
            curves[f"{t} merged alone ({name})"] = [(r["k"], 1 / r["single"][f"{t}_ade"]) for r in rows]
            curves[f"both merged ({name})"] = [(r["k"], 1 / r["both"][f"{t}_ade"]) for r in rows]
        panels[f"target: {t}"] = curves
    return panels


def alignment_table(per_fold: dict[str, list[dict[str, Any]]]) -> str:
    import statistics

    def cell(values: list[float | None]) -> str:
        known = [v for v in values if v is not None]
        if not known:  # a fine-tune that kept the pretrained weights has no direction: no cosine
            return "undefined (a zero task vector)"
        spread = statistics.stdev(known) if len(known) > 1 else 0.0
        missing = f" ({len(values) - len(known)} seed(s) with a zero task vector)" if len(known) < len(values) else ""
        return f"{statistics.fmean(known):.3f} ± {spread:.3f}{missing}"

    body = [[fold, cell([r["cosine"] for r in rows]), cell([r["plan_norm"] for r in rows]),
             cell([r["pred_norm"] for r in rows]), f"{rows[0]['coordinates']:,}"] for fold, rows in per_fold.items()]
    return markdown_grid(["fold", "cos(tau_plan, tau_pred)", "norm tau_plan", "norm tau_pred", "coordinates"], body)


def _run_minutes(runs: dict[str, list[StudyResult]]) -> str:
    per = {fold: sum(r.wall_seconds for r in rs) / 60 for fold, rs in runs.items()}
    return f"{sum(per.values()):.0f} min (" + ", ".join(f"{f} {m:.0f}" for f, m in per.items()) + ")"


def write_report(doc: dict[str, Any], claims: list[cl.Claim], figures: list[str], out: Path, name: str) -> None:
    runs = _runs(doc)
    cfg = doc["config"]
    where = "the built-in simulator" if cfg["data"] == "synthetic" else "ETH/UCY"
    lines = [f"# DPT paper reproduction on {where} ({cfg['model']} model)", "",
             f"Generated by `benchmarks/reproduce.py` on {doc['date']} in {doc['wall_seconds'] / 60:.1f} min "
             f"({doc['machine']}). Command: `{doc['command']}`. Stages found in the work folder are reused, not "
             f"rerun; the main-study runs themselves took {_run_minutes(runs)} (wall time per run, summed).", "",
             f"Pretraining: {StudyConfig.from_dict(cfg).describe_game()}. Configuration: `{json.dumps(cfg)}`.", "",
             "## Claims", "", rp.claims_section(claims), "",
             "## Skill conflict: Overlap(K) (%) over the whole model, mean ± std over seeds", "",
             "Fine-tuned (no DPT):", "", rp.overlap_table(runs, "plain"), "", "DPT materials:", "",
             rp.overlap_table(runs, "dpt"), "", "DPT materials, zeros counted as active (`--count-zeros`):", "",
             rp.overlap_table(runs, "dpt_count_zeros"), "",
             "Alignment of the plain plan and pred task vectors over the shared encoder (mean ± std over seeds):",
             "", alignment_table(doc.get("alignment", {})), ""]
    lines.append(rp.tables_section("Table 1: all baselines", rp.fold_rows(runs, TABLE1)))
    lines.append(rp.tables_section("Table 2: each merge without and with DPT", rp.fold_rows(runs, TABLE2)))
    lines.append(rp.tables_section(f"Table 2 with Sparse Merging at K = {HIGH_K:g}%", rp.fold_rows(runs, TABLE2_HIGH),
                                   "TA and TIES as above; SM and DPT + SM of the same materials merged at K = "
                                   f"{HIGH_K:g}% instead of {cfg['sm_k']:g}%."))
    k0 = cfg["sm_k"]
    for fold, s in doc["sweeps"].items():
        ks = s.get("ks", [k0])
        lines += [f"## Sweeps on {fold} (seed 0; DPT + SM at K = {', '.join(f'{k:g}%' for k in ks)})", ""]
        for setting, title in (("allocation", "allocation ratio (plan:pred)"), ("growth", "growth:frozen"),
                               ("forced_overlap", "forced overlap")):
            for k in ks:
                lines += [f"### {title}, DPT + SM at K = {k:g}%", "",
                          rp.sweep_table(sw.at_k(s[setting], k, k0), title.split(" (")[0]), ""]
        lines += ["### K sweep of Sparse Merging", "", rp.k_table(s["k"]), "",
                  "### Both Merged", "", rp.both_table(s["both_plain"], "plain"), "",
                  rp.both_table(s["both_dpt"], "DPT"), ""]
    for fold, inv in doc["investigations"].items():
        if "pretraining" not in inv:
            continue
        lines += [f"## Investigations on {fold}", "", "### pretraining objective (pretrained model, test split)", "",
                  rp.pretraining_table(inv["pretraining"]), "",
                  "### DPT learning rate (DPT + SM)", "",
                  rp.sweep_table([{**r, "setting": f"{r['setting']:g}, K={r.get('k', k0):g}%"}
                                  for r in inv["dpt_lr"]], "dpt lr"), "",
                  "### merge scope (Sparse Merging)", "", rp.sweep_table(inv["merge_scope"], "scope"), "",
                  "### analysis scope (Overlap(K) of the seed-0 materials)", "",
                  *[f"- {line}" for line in overlap_lines(inv.get("analysis_scope", {}))], "",
                  "### share of each task vector's squared norm in its top-K% coordinates (seed 0)", "",
                  *[f"- {name}: " + ", ".join(f"K={k:g}%: {100 * v:.1f}%" for k, v in curve)
                    for name, curve in inv.get("mass", {}).items()], ""]
        for part, title in (("capacity", "capacity: the {model} model"),
                            ("long", "longer training: {finetune_epochs} fine-tune / {dpt_epochs} DPT epochs")):
            if part in inv:
                others = _results(inv[part])
                seeds = ", ".join(str(o.seed) for o in others)
                lines += [f"### {title.format(**others[0].config)} (seed{'s' if len(others) > 1 else ''} {seeds})",
                          "", rp.markdown_table(rp.aggregate(others, (*TABLE2, *TABLE2_HIGH[-2:]))), "",
                          *[f"- {line}" for line in overlap_lines(others[0].overlap)], ""]
    lines += ["## Figures", "", *[f"![{f}]({f})" for f in figures if f.endswith(".png")], ""]
    (out / f"{name}.md").write_text("\n".join(lines))
    (out / f"{name}.json").write_text(json.dumps({**doc, "claims": [c.to_json() for c in claims]}, indent=1,
                                                 default=str) + "\n")


def main() -> None:
    args = parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    start, cfg, reporter = time.perf_counter(), build_config(args), Reporter()
    folds = [f for f in args.folds.split(",") if f]
    sweep_folds = [f for f in args.sweep_folds.split(",") if f in folds]
    doc: dict[str, Any] = {"config": cfg.to_dict(), "runs": {}, "sweeps": {}, "investigations": {}, "alignment": {}}
    for fold in sweep_folds + [f for f in folds if f not in sweep_folds]:  # sweeps first: they matter most
        ws = workspace(cfg, fold, args, reporter)
        reporter.line(f"== fold {fold}: {ws.spec.describe()}, {len(ws.splits()['train']):,} train / "
                      f"{len(ws.splits()['val']):,} val / {len(ws.test_samples()):,} test samples")
        doc["runs"][fold] = [r.to_json() for r in main_study(ws, args.seeds, args.jobs)]
        doc["alignment"][fold] = cached_json(ws.work / "alignment.json",
                                             {"seeds": args.seeds, "spec": ws.spec.to_dict()},
                                             lambda w=ws: alignment(w, args.seeds))
        if fold in sweep_folds:
            doc["sweeps"][fold] = sweeps(ws)
            doc["investigations"][fold] = investigations(ws, args, capacity=False)
    for fold in sweep_folds if args.capacity or args.long > 1 else []:
        doc["investigations"][fold] |= investigations(workspace(cfg, fold, args, reporter), args, capacity=True)
    doc["runs"] = {f: doc["runs"][f] for f in folds}
    doc |= {"wall_seconds": time.perf_counter() - start, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
            "machine": rp_machine(), "command": "python benchmarks/reproduce.py " + " ".join(_argv()),
            "timings": reporter.timings}
    args.out.mkdir(parents=True, exist_ok=True)
    claims = all_claims(doc)
    write_report(doc, claims, draw(doc, args.out), args.out, args.name)
    for c in claims:
        reporter.line(f"claim ({c.key}): {c.verdict}")
    reporter.line(f"wrote {args.out / args.name}.md in {(time.perf_counter() - start) / 60:.1f} min")


def rp_machine() -> str:
    from mergekit_dpt.study.results import machine_info

    m = machine_info()
    return f"{m['cpu']}, {m['cores']} cores, torch {m['torch']} with {m['torch_threads']} thread(s)"


def _argv() -> list[str]:
    import sys

    return sys.argv[1:]


if __name__ == "__main__":
    main()
