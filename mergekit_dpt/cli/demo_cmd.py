"""``dptmerge demo``: the DPT paper's pipeline on the built-in simulator, in one command.

Progress and one summary line per stage go to stderr; the table (or ``--json``) to stdout; ``--out``
gets ``results.json``, ``table.md``, ``tradeoff.png`` (every model in the plan ADE / pred ADE plane),
``overlap.png``, ``groups.png`` and ``mask_evolution.png``. The closing lines say what the run showed.
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import click

OUTPUT_FILES = ("results.json", "table.md", "tradeoff.png", "overlap.png", "groups.png", "mask_evolution.png")


@click.command("demo", context_settings={"help_option_names": ["-h", "--help"]})
@click.option("--quick", is_flag=True, help="The small run CI uses (a few minutes on 2 CPU cores).")
@click.option("--out", type=click.Path(file_okay=False, path_type=Path), default=Path("dptmerge-demo"),
              show_default=True, help="Folder for results.json, table.md and the figures.")
@click.option("--work", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Keep the checkpoints here (default: a temporary folder, removed at the end).")
@click.option("--seed", type=click.IntRange(min=0), default=0, show_default=True,
              help="Seeds the fine-tunes, DPT, joint training and joint reasoning.")
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@click.option("--threads", type=click.IntRange(min=0), default=1, show_default=True,
              help="CPU threads for torch (0: torch's default); 1 is fastest for these small models.")
@click.option("--jobs", type=click.IntRange(min=1), default=None,
              help="Worker processes for the stages that only need the pretrained model (fine-tunes, DPT, "
                   "PCGrad, CAGrad); the results do not depend on it.  [default: 2 where there are 2 cores]")
@click.option("--json", "as_json", is_flag=True, help="Print every number as JSON instead of the table.")
@click.option("--quiet", is_flag=True, help="No progress on stderr.")
def demo(quick: bool, out: Path, work: Path | None, seed: int, device: str, threads: int, jobs: int | None,
         as_json: bool, quiet: bool) -> None:
    """Pretrain, fine-tune, DPT, merge (TA, TIES, SM with and without DPT; JR; Ensemble; PCGrad, CAGrad),
    evaluate and analyse skill conflicts on the simulator; print a table like the paper's, draw
    tradeoff.png and say in three sentences what the run showed.

    The simulator's "robot" preset: a service robot patrols a circular route by pure pursuit and stops
    for people ahead (its future curves, unlike a pedestrian's), and most people give it way.
    Fine-tunes and DPT materials keep their best validation epoch (or the pretrained weights). The sizes
    are StudyConfig's "default" and "quick" modes (mergekit_dpt.study.config); benchmarks/reproduce.py
    runs the same study on ETH/UCY. With --jobs 2 the fine-tunes, DPT, PCGrad and CAGrad run in two
    worker processes; every stage seeds itself, so the numbers are those of --jobs 1.
    """
    import torch

    from mergekit_dpt.io.owned_files import check_owned
    from mergekit_dpt.motion.pipeline import check_device
    from mergekit_dpt.study import Reporter, StudyConfig
    from mergekit_dpt.study.parallel import default_jobs

    for name in OUTPUT_FILES:  # refused now, not after minutes of training
        check_owned(out / name)
    if threads:
        torch.set_num_threads(threads)
    cfg = StudyConfig.for_mode("quick" if quick else "default", seed=seed)
    reporter = Reporter(enabled=not quiet)
    reporter.line(f"dptmerge demo ({cfg.mode}): {cfg.model} model on the simulator ({cfg.n_samples} samples), "
                  f"pretraining: {cfg.describe_game()}")
    with tempfile.TemporaryDirectory(prefix="dptmerge-demo-") as tmp:
        root = work or Path(tmp)
        result = _run(cfg, root, reporter, check_device(device), jobs or default_jobs())
    out.mkdir(parents=True, exist_ok=True)
    notes = _write_outputs(result, out)
    if as_json:
        click.echo(json.dumps(result.to_json(), indent=2, default=str))
    else:
        _print_report(result)
    for note in notes:
        reporter.line(note)
    reporter.line(f"done in {reporter.elapsed():.0f} s; wrote {out}/")


def _run(cfg: Any, root: Path, reporter: Any, device: str, jobs: int) -> Any:
    from mergekit_dpt.study import Workspace, make_spec, run_study

    ws = Workspace(cfg, make_spec(cfg), root, reporter, device=device, cache_dir=root / "cache")
    return run_study(ws, jobs=jobs)


def _write_outputs(result: Any, out: Path) -> list[str]:
    from mergekit_dpt.io.owned_files import write_owned
    from mergekit_dpt.study import aggregate
    from mergekit_dpt.study import figures as fig
    from mergekit_dpt.study.render import markdown_table, overlap_lines
    from mergekit_dpt.study.story import closing_lines
    from mergekit_dpt.study.tradeoff import tradeoff_figure

    write_owned(out / "results.json", json.dumps(result.to_json(), indent=2, default=str) + "\n")
    table = markdown_table(aggregate([result]))
    lines = [f"# dptmerge demo ({result.config['mode']}), {result.data}, seed {result.seed}", "", table, ""]
    lines += [f"- {line}" for line in overlap_lines(result.overlap)]
    lines += ["", *[f"- {line}" for line in closing_lines(aggregate([result]), _cosine(result))]]
    write_owned(out / "table.md", "\n".join(lines) + "\n")
    log = result.dpt.get("mask_evolution") or []
    rows = aggregate([result])
    title = f"dptmerge demo ({result.config['mode']}), seed {result.seed}"
    jobs: dict[str, Any] = {"tradeoff.png": lambda p: tradeoff_figure(rows, p, title),
            "overlap.png": lambda p: fig.overlap_figure(result.overlap, p),
            "groups.png": lambda p: fig.groups_figure(result.overlap, result.config["group_k"], p)}
    if log:
        jobs["mask_evolution.png"] = lambda p: fig.mask_evolution_figure(log, p)
    _, message = fig.write_figures(jobs, out)
    return [message] if message else []


def _print_report(result: Any) -> None:
    from rich.console import Console

    from mergekit_dpt.study import aggregate
    from mergekit_dpt.study.claims import claim_a, claim_b, claim_c, claim_d
    from mergekit_dpt.study.render import overlap_lines, rich_table
    from mergekit_dpt.study.story import closing_lines

    console = Console(width=max(Console().width, 130))
    rows = aggregate([result])
    n = int(result.methods[0].metrics["n_samples"])
    title = (f"{result.data}, test split ({n:,} samples), seed {result.seed}: best per metric in bold, "
             "references in italics")
    console.print(rich_table(rows, title))
    for line in overlap_lines(result.overlap):
        console.print(line, highlight=False)
    by = {r.name: r for r in rows}
    for claim in (claim_a([result.overlap["plain"]]), claim_b(by, [result.overlap["dpt"]]), claim_c(by), claim_d(by)):
        console.print(f"claim ({claim.key}) {claim.statement}: [bold]{claim.verdict}[/bold] — {claim.evidence}",
                      highlight=False)
    kept = (result.extras or {}).get("kept") or {}
    if kept:
        console.print("kept on validation: " + "; ".join(f"{k}: {v}" for k, v in kept.items()), highlight=False)
    console.print("What you saw (tradeoff.png draws it):", highlight=False)
    for line in closing_lines(rows, _cosine(result)):
        console.print(f"  - {line}", highlight=False)


def _cosine(result: Any) -> float | None:
    value = ((result.extras or {}).get("encoder_cosine") or {}).get("plain")
    return float(value) if value is not None else None
