"""``dptmerge motion``: pretrain, fine-tune and evaluate the reference unified motion model.

Results go to stdout (``--json`` for machine-readable output); progress bars and per-epoch logs go
to stderr. Heavy imports (torch, the model) happen inside the commands.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, TypeVar

import click

if TYPE_CHECKING:
    from mergekit_dpt.motion.data.spec import DataSpec
    from mergekit_dpt.motion.metrics import MotionMetrics
    from mergekit_dpt.motion.pipeline import RunSummary
    from mergekit_dpt.motion.train import EpochRecord

F = TypeVar("F", bound=Callable[..., Any])
FOLDS = ("eth", "hotel", "univ", "zara1", "zara2")


def data_options(fn: F) -> F:
    options = [
        click.option("--data", "data", metavar="SPEC", default=None,
                     help="synthetic[:N | :n=N,peds=P,walls=0|1,seed=S], eth_ucy:PATH, jrdb:PATH or jta:PATH "
                          "(default for finetune/evaluate: the data the model was trained on)."),
        click.option("--fold", default=None, metavar="FOLD",
                     help=f"eth_ucy: held-out fold ({', '.join(FOLDS)}) or a scene name."),
        click.option("--eth-source", type=click.Choice(["2p5fps", "sgan"]), default=None,
                     help="eth_ucy: ETH from the true 0.4 s file (2p5fps, default) or the common 0.667 s one."),
        click.option("--stride", type=click.IntRange(min=1), default=None,
                     help="Train/val windows start every STRIDE steps (test: every step). Default 1."),
        click.option("--max-neighbours", type=click.IntRange(min=0), default=None,
                     help="Neighbour slots per sample (nearest kept). Default 16."),
        click.option("--protocol", type=click.Choice(["dpt", "social-transmotion"]), default=None,
                     help="jrdb/jta: how scenes become samples. dpt (default): neighbours chosen per window from "
                          "the observed steps, nearest first, capped. social-transmotion: Social-Transmotion's "
                          "loader (the paper's numbers): every agent within 6 m at any frame, no cap, file order; "
                          "no rotation on JTA."),
        click.option("--cache-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
                     help="Where built samples are cached "
                          "(default $MERGEKIT_DPT_CACHE or ~/.cache/mergekit_dpt/motion)."),
        click.option("--no-cache", is_flag=True, help="Build the samples without reading or writing the cache."),
    ]
    for option in reversed(options):
        fn = option(fn)
    return fn


threads_option = click.option(
    "--threads", type=click.IntRange(min=0), default=0,
    help="CPU threads for torch (0: torch's default). 1 is often fastest on a busy machine.",
)


def train_options(default_epochs: int, default_lr: float) -> Callable[[F], F]:
    def decorate(fn: F) -> F:
        options = [
            click.option("--epochs", type=click.IntRange(min=1), default=default_epochs, show_default=True,
                         help="Passes over the training split."),
            click.option("--batch-size", type=click.IntRange(min=1), default=64, show_default=True,
                         help="Samples per batch."),
            click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=default_lr, show_default=True,
                         help="Adam learning rate (betas 0.9, 0.99), x0.1 over the last 20% of the epochs."),
            click.option("--seed", type=int, default=0, show_default=True,
                         help="Seeds initialisation, shuffling, rotations, token masking and dropout."),
            click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True),
            threads_option,
            click.option("--no-rotate", is_flag=True, help="No random-rotation augmentation of training samples."),
            click.option("--keep-last", is_flag=True, help="Keep the last epoch (default: the best on val)."),
            click.option("--json", "as_json", is_flag=True, help="Print the summary as JSON."),
        ]
        for option in reversed(options):
            fn = option(fn)
        return fn

    return decorate


@click.group("motion", context_settings={"help_option_names": ["-h", "--help"]})
def motion() -> None:
    """Train and evaluate the reference unified motion model (shared encoder, plan + pred decoders)."""


@motion.command("pretrain")
@data_options
@click.option("--config", "config_name", type=click.Choice(["tiny", "small", "paper"]), default="small",
              show_default=True, help="Model size.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The pretrained checkpoint (.safetensors).")
@click.option("--lambda-col", type=click.FloatRange(min=0), default=0.1, show_default=True,
              help="Weight of the collision terms.")
@click.option("--planner-sign", type=click.Choice(["+1", "-1"]), default="+1", show_default=True,
              help="+1 penalises plans costlier than the ground truth; -1 is the paper's printed sign.")
@click.option("--forecaster-term", type=click.Choice(["paper", "adversarial", "cooperative", "none"]),
              default="paper", show_default=True,
              help="The forecaster's collision term: paper = lambda*(C(gt plan, gt) - C(gt plan, pred)) as printed "
                   "(adversarial); adversarial = -lambda*regret; cooperative = +lambda*regret (Kedia et al.'s "
                   "code); none = pure ADE.")
@click.option("--forecaster-lambda", type=click.FloatRange(min=0), default=None,
              help="Weight of the forecaster's term (default: --lambda-col).")
@click.option("--dropout", type=click.FloatRange(min=0, max=1, max_open=True), default=None,
              help="Dropout of the model (default: the config's, 0.1).")
@train_options(default_epochs=10, default_lr=5e-4)
def pretrain_cmd(config_name: str, output: Path, lambda_col: float, planner_sign: str, forecaster_term: str,
                 forecaster_lambda: float | None, dropout: float | None, **opts: Any) -> None:
    """Joint pretraining with the game-theoretic alternating loss (planner step, then forecaster step)."""
    from mergekit_dpt.motion.losses import GameLoss
    from mergekit_dpt.motion.model import preset
    from mergekit_dpt.motion.pipeline import pretrain

    _use_threads(opts["threads"])
    spec = _required_spec(opts)
    game = GameLoss(lam=lambda_col, planner_sign=float(planner_sign), forecaster_term=forecaster_term,
                    forecaster_lam=forecaster_lambda)
    extra = {} if dropout is None else {"dropout": dropout}
    model_cfg = preset(config_name, cues=spec.cues, max_agents=max(64, spec.agent_slots), **extra)
    with _Progress(opts["as_json"]) as progress:
        summary = pretrain(spec, model_cfg, _train_cfg(opts), output, game=game, batch_size=opts["batch_size"],
                           cache_dir=_cache(opts), device=opts["device"], rotate=not opts["no_rotate"],
                           on_batch=progress.batch, on_epoch=progress.epoch)
    _print_summary(summary, opts["as_json"])


@motion.command("finetune")
@data_options
@click.option("--task", type=click.Choice(["plan", "pred"]), required=True,
              help="plan: ADE + collision regret against the frozen base's predictions; pred: pure ADE.")
@click.option("--base", type=click.Path(exists=True, dir_okay=False, path_type=Path), required=True,
              help="The pretrained checkpoint.")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path), required=True,
              help="The material checkpoint (.safetensors).")
@click.option("--lambda-col", type=click.FloatRange(min=0), default=0.1, show_default=True,
              help="Weight of the collision regret (plan task).")
@train_options(default_epochs=5, default_lr=1e-4)
def finetune_cmd(task: str, base: Path, output: Path, lambda_col: float, **opts: Any) -> None:
    """Fine-tune a pretrained model on one task into a material model."""
    from mergekit_dpt.motion.pipeline import finetune

    _use_threads(opts["threads"])
    with _Progress(opts["as_json"]) as progress:
        summary = finetune(base, task, _train_cfg(opts), output, spec=_spec(opts, required=False), lam=lambda_col,
                           batch_size=opts["batch_size"], cache_dir=_cache(opts), device=opts["device"],
                           rotate=not opts["no_rotate"], on_batch=progress.batch, on_epoch=progress.epoch)
    _print_summary(summary, opts["as_json"])


@motion.command("evaluate")
@click.argument("models", nargs=-1, type=click.Path(exists=True, dir_okay=False, path_type=Path))
@data_options
@click.option("--split", type=click.Choice(["test", "val", "train"]), default="test", show_default=True)
@click.option("--batch-size", type=click.IntRange(min=1), default=128, show_default=True)
@click.option("--device", type=click.Choice(["cpu", "cuda"]), default="cpu", show_default=True)
@threads_option
@click.option("--json", "as_json", is_flag=True, help="Print the metrics as JSON.")
def evaluate_cmd(models: tuple[Path, ...], split: str, batch_size: int, device: str, as_json: bool,
                 **opts: Any) -> None:
    """Plan ADE/FDE, collision rate (with the ground-truth plan's own), miss rate, pred ADE/FDE per model.

    A constant-velocity row is always added. Without MODELS only the baseline is evaluated (needs --data).
    """
    from mergekit_dpt.motion.pipeline import evaluate_models

    _use_threads(opts["threads"])
    spec = _spec(opts, required=False) if models else _required_spec(opts)
    rows = evaluate_models(list(models), spec, split=split, batch_size=batch_size, cache_dir=_cache(opts),
                           device=device)
    if as_json:
        click.echo(json.dumps({"split": split, "rows": [{"model": n, **m.to_json()} for n, m in rows]}, indent=2))
    else:
        _print_table(rows, split)
    if rows:
        _echo_left_out(rows[0][1])  # the ground truth, hence what is left out, is the same for every row


@motion.command("dpt")
@data_options
@click.option("--base", type=click.Path(exists=True, dir_okay=False, path_type=Path), required=True,
              help="The pretrained checkpoint (Theta_0).")
@click.option("-o", "--output", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Folder for base/plan/pred materials, plan/pred mask files, run.json and log.jsonl.")
@click.option("--allocation", default="50:50", show_default=True, metavar="PLAN:PRED|auto",
              help="Share of the encoder each task may own (normalised), or 'auto' (a gradient probe decides).")
@click.option("--growth", default="1:1", show_default=True, metavar="GROWTH:FROZEN",
              help="Steps with growing masks vs steps with fixed masks (the paper tries 1:3, 1:1, 3:1).")
@click.option("--forced-overlap", type=click.FloatRange(min=0, max=1, max_open=True), default=0.0,
              show_default=True, help="Share of each new allocation drawn from the other task's mask.")
@click.option("--lr-plan", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Learning rate of the plan copy (default: --lr).")
@click.option("--lr-pred", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Learning rate of the pred copy (default: --lr).")
@click.option("--lambda-col", type=click.FloatRange(min=0), default=0.1, show_default=True,
              help="Weight of the plan task's collision regret.")
@click.option("--state", "state_path", type=click.Path(dir_okay=False, path_type=Path), default=None,
              help="Resumable training state (written every 50 steps; rerun to continue after a crash).")
@train_options(default_epochs=2, default_lr=1e-4)
def dpt_cmd(base: Path, output: Path, allocation: str, growth: str, forced_overlap: float, lr_plan: float | None,
            lr_pred: float | None, lambda_col: float, state_path: Path | None, **opts: Any) -> None:
    """Disjoint Parameter Training: plan and pred materials that own disjoint encoder coordinates."""
    from mergekit_dpt.motion.dpt_stage import dpt_materials, parse_growth, parse_ratio
    from mergekit_dpt.motion.pipeline import check_device, spec_of

    _use_threads(opts["threads"])
    spec = _spec(opts, required=False) or spec_of(base)
    rates = {"plan": lr_plan or opts["lr"], "pred": lr_pred or opts["lr"]}
    summary = dpt_materials(
        base, output, spec, allocation=parse_ratio(allocation), growth=parse_growth(growth), epochs=opts["epochs"],
        lr=rates, batch_size=opts["batch_size"], forced_overlap=forced_overlap, lam=lambda_col, seed=opts["seed"],
        device=check_device(opts["device"]), cache_dir=_cache(opts), rotate=not opts["no_rotate"],
        progress=not opts["as_json"], state_path=state_path,
    )
    if opts["as_json"]:
        click.echo(json.dumps(summary.to_dict(), indent=2))
        return
    click.echo(f"dpt: wrote {summary.output}/ (plan, pred materials and masks, run.json, log.jsonl)")
    share = ", ".join(f"{t} {summary.mask_sizes[t]:,} ({100 * summary.mask_sizes[t] / max(summary.scope_size, 1):.1f}%)"
                      for t in summary.mask_sizes)
    click.echo(f"  encoder scope {summary.scope_size:,} coordinates; masks: {share}; {summary.steps} steps in "
               f"{summary.seconds:.1f} s")
    for task, m in summary.val.items():
        click.echo(f"  val {task} material: plan ADE {_num(m.plan_ade)} | pred ADE {_num(m.pred_ade)} | "
                   f"collision {_num(m.collision_rate)} (GT {_num(m.gt_collision_rate)})")


def _spec(opts: dict[str, Any], required: bool) -> DataSpec | None:
    from mergekit_dpt.errors import DataError
    from mergekit_dpt.motion.data.spec import parse_data_spec

    if opts["data"] is None:
        if required:
            raise DataError("--data is required here: synthetic, eth_ucy:PATH, jrdb:PATH or jta:PATH")
        extra = [k for k in ("fold", "eth_source", "stride", "max_neighbours", "protocol") if opts[k] is not None]
        if extra:
            raise DataError(f"--{extra[0].replace('_', '-')} needs --data")
        return None
    return parse_data_spec(opts["data"], fold=opts["fold"], eth_source=opts["eth_source"], stride=opts["stride"],
                           max_neighbours=opts["max_neighbours"], protocol=opts["protocol"])


def _use_threads(threads: int) -> None:
    if threads:
        import torch

        torch.set_num_threads(threads)


def _required_spec(opts: dict[str, Any]) -> DataSpec:
    spec = _spec(opts, required=True)
    if spec is None:  # unreachable: _spec raises when required data is absent
        raise click.UsageError("--data is required")
    return spec


def _cache(opts: dict[str, Any]) -> Path | None:
    from mergekit_dpt.motion.data.spec import default_cache_dir

    if opts["no_cache"]:
        return None
    return opts["cache_dir"] or default_cache_dir()


def _train_cfg(opts: dict[str, Any]) -> Any:
    from mergekit_dpt.motion.train import TrainConfig

    return TrainConfig(epochs=opts["epochs"], lr=opts["lr"], seed=opts["seed"], keep_best=not opts["keep_last"])


class _Progress:
    """A rich progress bar on stderr over all batches of all epochs, and one log line per epoch."""

    def __init__(self, quiet: bool) -> None:
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

        self.console = Console(stderr=True)
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                                 TimeRemainingColumn(), console=self.console, transient=True)
        self.task: Any = None
        self.quiet = quiet

    def __enter__(self) -> _Progress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(None, None, None)

    def batch(self, epoch: int, i: int, n: int, losses: dict[str, float]) -> None:
        if self.task is None:
            self.task = self.progress.add_task("training", total=n)
        text = " ".join(f"{k} {v:.3f}" for k, v in losses.items())
        self.progress.update(self.task, completed=i + 1, total=n, description=f"epoch {epoch + 1} {text}")

    def epoch(self, record: EpochRecord) -> None:
        losses = " ".join(f"{k} {v:.4f}" for k, v in record.losses.items())
        self.console.print(f"epoch {record.epoch + 1}: loss {losses} | val plan ADE {_num(record.val.plan_ade)} "
                           f"pred ADE {_num(record.val.pred_ade)} | {record.seconds:.1f} s")


def _print_summary(summary: RunSummary, as_json: bool) -> None:
    if as_json:
        click.echo(json.dumps(summary.to_dict(), indent=2))
        return
    v = summary.val
    click.echo(f"{summary.stage}: wrote {summary.output}")
    click.echo(f"  data {summary.data}: {summary.n_train} training samples; model {summary.n_params:,} parameters")
    click.echo(f"  {summary.epochs} epoch(s) in {summary.wall_seconds:.1f} s ({summary.samples_per_s:.0f} samples/s); "
               f"{summary.kept}")
    click.echo(f"  val: plan ADE {_num(v.plan_ade)} FDE {_num(v.plan_fde)} | pred ADE {_num(v.pred_ade)} "
               f"FDE {_num(v.pred_fde)} | collision {_num(v.collision_rate)} (GT {_num(v.gt_collision_rate)}) "
               f"| miss {_num(v.miss_rate)}")
    _echo_left_out(v)


def _print_table(rows: list[tuple[str, MotionMetrics]], split: str) -> None:
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"{split} split, {rows[0][1].n_samples} samples" if rows else split)
    for col in ("model", "plan ADE", "plan FDE", "Col", "GT Col", "MR", "pred ADE", "pred FDE"):
        table.add_column(col, justify="left" if col == "model" else "right")
    for name, m in rows:
        values = (m.plan_ade, m.plan_fde, m.collision_rate, m.gt_collision_rate, m.miss_rate, m.pred_ade, m.pred_fde)
        table.add_row(name, *(_num(x) for x in values))
    Console(width=max(120, 60 + max(len(n) for n, _ in rows))).print(table)


def _num(value: float) -> str:
    """A metric for a table or log line; ``n/a`` when it had nothing to score (NaN)."""
    return f"{value:.4f}" if math.isfinite(value) else "n/a"


def _echo_left_out(m: MotionMetrics) -> None:
    """One stderr line saying which ego ground-truth steps and samples were not scored, if any."""
    if not m.n_missing_plan_steps:
        return
    click.echo(f"note: {m.n_missing_plan_steps} ego future step(s) without ground truth were not scored; "
               f"{m.n_no_plan_future} of {m.n_samples} sample(s) had none (left out of ADE and collisions), "
               f"{m.n_no_plan_final} lack the final step (left out of FDE and miss rate)", err=True)
