"""``dptmerge merge``: merge checkpoints with a registered method, streamed tensor by tensor."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import click

from mergekit_dpt.cli.common import echo_json, input_options, overwrite_flag, quiet_flag, stderr_console

if TYPE_CHECKING:
    from mergekit_dpt.taskvector.options import InputOptions

DTYPE_CHOICES = ["same", "float32", "float64", "bfloat16", "float16"]


def _pairs(values: tuple[str, ...], option: str, what: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in values:
        key, sep, value = item.partition("=")
        if not sep or not key.strip() or not value.strip():
            raise click.BadParameter(f"expected {what}, got {item!r}", param_hint=option)
        if key.strip() in out:
            raise click.BadParameter(f"{key.strip()!r} is given twice", param_hint=option)
        out[key.strip()] = value.strip()
    return out


@contextmanager
def _progress(quiet: bool) -> Iterator[Callable[[Any], None] | None]:
    """A rich progress bar on stderr (tensors, bytes/s, ETA), or None when quiet / not a terminal."""
    import os

    if quiet or (not sys.stderr.isatty() and os.environ.get("DPTMERGE_PROGRESS") != "1"):
        yield None
        return
    from rich.progress import BarColumn, DownloadColumn, Progress, TextColumn, TimeRemainingColumn, TransferSpeedColumn

    columns = (TextColumn("[bold]{task.description}"), BarColumn(), DownloadColumn(), TransferSpeedColumn(),
               TimeRemainingColumn())
    with Progress(*columns, console=stderr_console(), transient=True) as bar:
        tasks: dict[str, Any] = {}

        def update(event: Any) -> None:
            if event.stage not in tasks:
                tasks[event.stage] = bar.add_task(event.stage, total=event.total)
            description = f"{event.stage} {event.tensors}/{event.tensors_total} tensors"
            bar.update(tasks[event.stage], completed=event.done, total=event.total, description=description)

        yield update


@click.command("merge")
@click.argument("inputs", nargs=-1, type=click.Path(dir_okay=True))
@click.option("-m", "--method", metavar="NAME", help="Merge method (see 'dptmerge methods list').")
@input_options(base_help="The pretrained checkpoint theta_0 (file or HF folder).",
               dtype=(DTYPE_CHOICES, None, "Output dtype of floating tensors.  [default: same]"))
@click.option("-o", "--output", type=click.Path(dir_okay=True),
              help="Output: a .safetensors file, or a folder (HF layout, sharded, with the base's config files).")
@click.option("--recipe", type=click.Path(dir_okay=False), help="A TOML recipe, or a mergekit-style YAML config.")
@click.option("--explain", "explain_only", is_flag=True,
              help="With --recipe: print, per tensor group, the method, models and parameter values the recipe "
                   "resolves to (gradients and filters evaluated), without reading tensor data; write nothing.")
@click.option("--k", "k", metavar="PERCENT",
              help="Mask ratio K of top-K methods, in (0, 100]; per input by task name (plan=1,pred=10); or "
                   "'auto' (see --score).")
@click.option("--k-candidates", metavar="K1,K2,...", help="Candidates of --k auto.  [default: 1,2,5,10,20,40]")
@click.option("--score", "score", metavar="MODULE:FUNCTION|motion",
              help="--k auto: a callable(state_dict) -> float (lower is better), or 'motion' for the bundled "
                   "motion model's validation error.")
@click.option("--lambda", "lam", type=float, metavar="FLOAT", help="Scaling coefficient lambda.")
@click.option("--weights", metavar="W1,W2,...", help="One weight per input (default 1 each).")
@click.option("-p", "--param", "params", multiple=True, metavar="KEY=VALUE",
              help="Any other method parameter (validated; see 'dptmerge methods show NAME'). Repeatable.")
@click.option("--mask", "masks", multiple=True, metavar="TASK=FILE",
              help="Restrict a task vector to a DPT mask file (TASK: name, input path or 1-based index).")
@click.option("--seed", type=click.IntRange(min=0), help="Seed of random methods (DARE, DELLA).  [default: 0]")
@click.option("--max-shard-size", metavar="SIZE", help="Shard size of folder outputs, e.g. 2GB (default 5GB).")
@click.option("--to-lora", "to_lora", type=click.IntRange(min=1), metavar="RANK",
              help="Write the merged task vector (merged - base) as a PEFT LoRA adapter folder of this rank.")
@click.option("--lora-min-energy", type=click.FloatRange(0.0, 1.0, min_open=True), metavar="SHARE",
              help="With --to-lora: per tensor, the smallest rank <= RANK keeping this share of sum(s_i^2).")
@overwrite_flag
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch threads. The work is chunked and memory-bound; one thread avoids oversubscription.")
@click.option("--device", default="cpu", show_default=True, metavar="cpu|cuda|cuda:N",
              help="Where tensors are computed; each is moved there and back (README: what is bit-identical).")
@quiet_flag
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def merge(inputs: tuple[str, ...], method: str | None, options: InputOptions, output: str | None,
          recipe: str | None, explain_only: bool, k: str | None, k_candidates: str | None, score: str | None,
          lam: float | None, weights: str | None, params: tuple[str, ...], masks: tuple[str, ...],
          seed: int | None, max_shard_size: str | None, to_lora: int | None, lora_min_energy: float | None,
          overwrite: bool, threads: int, device: str, quiet: bool, as_json: bool) -> None:
    """Merge INPUTS (fine-tuned checkpoints or task vectors) onto --base with --method.

    \b
    Examples:
      dptmerge merge --method sparse --k 1 --base base.safetensors plan.safetensors pred.safetensors -o m.safetensors
      dptmerge merge --method ties --k 20 -p scope=tensor --base base/ ft1/ ft2/ -o merged/
      dptmerge merge --recipe mergekit.yml -o merged/

    Every option is validated before a file is read. The output is written atomically and carries
    the method, parameters, seed and inputs in its metadata.
    """
    import torch

    from mergekit_dpt.devices import parse_device

    torch.set_num_threads(threads)
    parse_device(device)  # an unavailable device: exit 1 before any file is read
    raw = _method_params(params, k, lam)
    mask_map = _pairs(masks, "--mask", "TASK=FILE")
    if explain_only:
        _explain(recipe, inputs, method)
        return
    if recipe is not None:
        if inputs or method or options.base:
            raise click.UsageError("--recipe gives the method, the base and the inputs; do not repeat them")
        job = _from_recipe(recipe, options, raw, output, seed, max_shard_size, mask_map, weights)
    else:
        if not method or not inputs:
            raise click.UsageError("give --method and at least one input (or --recipe FILE)")
        job = MergeJob(method, list(inputs), options.replace(names=_names(options.names)), raw, weights, mask_map,
                       output or "", seed or 0, max_shard_size)
    if not job.output:
        raise click.UsageError("give the output path with -o/--output")
    job.params = _per_input(job.params, job.method, job.options.names, job.inputs)
    job.auto = _auto(job.params, score, k_candidates)
    job.overwrite = overwrite  # never from a recipe: a shared recipe must not replace a user's files
    job.lora = _lora(job, to_lora, lora_min_energy)
    job.device = device
    _run(job, quiet, as_json)


@dataclass
class MergeJob:
    """One merge, as the flags (or a recipe with the flags over it) describe it."""

    method: str
    inputs: list[Any]
    options: InputOptions
    params: dict[str, Any]
    weights: str | list[float] | None
    masks: dict[str, Any]
    output: str  # "" when not given (refused)
    seed: int
    max_shard_size: str | None
    overwrite: bool = False
    auto: tuple[str, str | None] | None = None  # --k auto: (score, candidates)
    lora: tuple[int, float | None] | None = None  # --to-lora: (rank, min energy)
    recipe: Any = None  # the parsed recipe, when the merge comes from one
    device: str = "cpu"  # --device

    def arguments(self) -> dict[str, Any]:
        """The keyword arguments of :func:`mergekit_dpt.merge.merge` (but the parameters)."""
        return {"names": self.options.names, "weights": self.weights, "masks": self.masks, "seed": self.seed,
                "options": self.options, "device": self.device}


def _names(names: Any) -> list[str] | None:
    return [n.strip() for n in names.split(",")] if isinstance(names, str) else names


def _method_params(params: tuple[str, ...], k: str | None, lam: float | None) -> dict[str, Any]:
    """``-p KEY=VALUE`` with ``--k`` and ``--lambda`` folded in (each given once)."""
    raw: dict[str, Any] = dict(_pairs(params, "-p/--param", "KEY=VALUE"))
    for flag, key, value in (("--k", "k", k), ("--lambda", "lambda", lam)):
        if value is not None:
            if key in raw:
                raise click.BadParameter(f"give {key} either as {flag} or as -p {key}=...", param_hint=flag)
            raw[key] = value
    return raw


def _lora(job: MergeJob, rank: int | None, min_energy: float | None) -> tuple[int, float | None] | None:
    """``--to-lora RANK``: the merged task vector, computed in float32, written as a PEFT adapter."""
    if rank is None:
        if min_energy is not None:
            raise click.UsageError("--lora-min-energy needs --to-lora RANK (the largest rank allowed)")
        return None
    if job.options.base is None:
        raise click.UsageError("--to-lora needs --base: an adapter is a task vector of the base model")
    if job.options.dtype not in (None, "same", "float32"):
        raise click.UsageError("--dtype does not apply to --to-lora (LoRA factors are written in float32)")
    job.options = job.options.replace(dtype="float32")
    return rank, min_energy


def _auto(params: dict[str, Any], score: str | None, k_candidates: str | None) -> tuple[str, str | None] | None:
    """``--k auto`` with its score and candidates, validated before any file is read."""
    auto = params.get("k") == "auto"
    if auto and score is None:
        raise click.UsageError("--k auto needs --score MODULE:FUNCTION (or --score motion)")
    if not auto and (score is not None or k_candidates is not None):
        raise click.UsageError("--score and --k-candidates only go with --k auto")
    if not auto or score is None:
        return None
    from mergekit_dpt.merge.auto import parse_candidates

    parse_candidates(k_candidates)
    return score, k_candidates


def _per_input(params: dict[str, Any], method: Any, names: Sequence[str] | None, inputs: list[str]) -> dict[str, Any]:
    """Per-input values of per-task parameters are written by task name: ``--k plan=1,pred=10``.

    They are turned into one value per input, in input order; a bare list (``--k 1,10``) is refused,
    since in ``analyze`` the same spelling means several K levels.
    """
    from mergekit_dpt.errors import split_items
    from mergekit_dpt.merge.params import schema
    from mergekit_dpt.merge.registry import get_method
    from mergekit_dpt.taskvector.loading import default_names

    per_task = {info.name for info in schema(get_method(method).params) if info.per_task}
    tasks = list(names) if names else default_names([str(i) for i in inputs])
    out = dict(params)
    for key, value in params.items():
        if key not in per_task or not isinstance(value, str) or value == "auto":
            continue
        items = split_items(value, f"the value of {key}")
        if all("=" not in item for item in items):
            if len(items) > 1:
                example = ",".join(f"{t}={v}" for t, v in zip(tasks, items))
                raise click.BadParameter(f"one {key} per input is written by task name, e.g. {example} "
                                         f"(tasks: {', '.join(tasks)})", param_hint=key)
            continue
        given = _pairs(tuple(items), key, "TASK=VALUE pairs")
        unknown, missing = sorted(set(given) - set(tasks)), [t for t in tasks if t not in given]
        if unknown or missing:
            raise click.BadParameter(f"{key} must give every task a value, by name: tasks are {', '.join(tasks)}"
                                     + (f"; unknown: {', '.join(unknown)}" if unknown else "")
                                     + (f"; missing: {', '.join(missing)}" if missing else ""), param_hint=key)
        out[key] = ",".join(given[t] for t in tasks)
    return out


def _from_recipe(path: str, flags: InputOptions, raw: dict[str, Any], output: str | None, seed: int | None,
                 max_shard_size: str | None, masks: dict[str, str], weights: str | None) -> MergeJob:
    """The recipe's merge, with every flag given on the command line taking precedence."""
    from mergekit_dpt.merge.recipes import load_recipe
    from mergekit_dpt.merge.recipes.run import adapted_models
    from mergekit_dpt.taskvector.options import InputOptions

    r = load_recipe(path)
    opts = r.options
    base, inputs = adapted_models(r)
    from_recipe = InputOptions(base=base, names=r.names, include=opts.get("include"), exclude=opts.get("exclude"),
                               allow_missing=bool(opts.get("allow_missing", False)),
                               allow_nonfinite=bool(opts.get("allow_nonfinite", False)),
                               task_vectors=bool(opts.get("task_vectors", False)), dtype=opts.get("dtype"))
    options = from_recipe.overlay(flags.replace(names=_names(flags.names)))
    if r.config is not None and not r.config.uniform() and (raw or masks or weights is not None or flags.names):
        raise click.UsageError(f"{path} sets its parameters per tensor (slices, gradients or filters); change them "
                               "in the YAML, not with -p/--k/--lambda/--weights/--mask/--names")
    return MergeJob(r.method, inputs, options, {**r.params, **raw},
                    weights if weights is not None else r.weights, {**r.masks, **masks},
                    output or opts.get("output") or "", seed if seed is not None else opts.get("seed", 0),
                    max_shard_size or opts.get("max_shard_size"), recipe=r)


def _explain(recipe: str | None, inputs: tuple[str, ...], method: str | None) -> None:
    """``--explain``: what a mergekit recipe resolves to, tensor group by tensor group (no tensor data read)."""
    if recipe is None or inputs or method:
        raise click.UsageError("--explain goes with --recipe FILE (and nothing else to merge)")
    from mergekit_dpt.merge.recipes import explain

    click.echo(explain(recipe))


def _run(job: MergeJob, quiet: bool, as_json: bool) -> None:
    from mergekit_dpt.merge.api import merge as run_merge

    chosen = None
    if job.auto is not None:
        chosen = _choose_k(job)
        job.params["k"] = chosen.best
    result = _recipe_result(job) if job.recipe is not None and job.recipe.config is not None else \
        run_merge(job.method, job.options.base, job.inputs, **job.arguments(), **job.params)
    if job.lora is not None:
        _save_lora(job, result, quiet, as_json)
        return
    with result, _progress(quiet or as_json) as progress:
        summary = result.save(job.output, max_shard_size=job.max_shard_size, progress=progress,
                              overwrite=job.overwrite)
    if as_json:
        payload = summary.to_json()
        if chosen is not None:
            payload["auto_k"] = chosen.to_json()
        echo_json(payload)
        return
    if quiet:
        return  # -q: errors and warnings only
    if chosen is not None:
        ranked = ", ".join(f"K={k:g}%: {s:.4g}" for k, s in chosen.scores.items())
        click.echo(f"--k auto chose K = {chosen.best:g}% (validation score, lower is better: {ranked})")
    click.echo(f"merged {summary.tensors_merged} tensors ({summary.num_params:,} parameters) with "
               f"{summary.method} into {summary.output[0] if len(summary.output) == 1 else job.output} "
               f"in {summary.seconds:.2f} s")


def _recipe_result(job: MergeJob) -> Any:
    """A mergekit config: slices, per-tensor parameters and mergekit's side files (tokenizer, config.json)."""
    import dataclasses

    from mergekit_dpt.merge.recipes import merge_recipe

    recipe = dataclasses.replace(job.recipe, params=job.params, weights=job.weights)
    arguments = {k: v for k, v in job.arguments().items() if k not in ("weights", "seed", "options")}
    opts = job.options
    return merge_recipe(recipe, dtype=opts.dtype, seed=job.seed, task_vectors=opts.task_vectors,
                        allow_missing=opts.allow_missing, include=opts.include, exclude=opts.exclude,
                        allow_nonfinite=opts.allow_nonfinite, **arguments)


def _save_lora(job: MergeJob, result: Any, quiet: bool, as_json: bool) -> None:
    from mergekit_dpt.adapters import save_lora
    from mergekit_dpt.cli.common import lora_summary, progress_bar

    assert job.lora is not None
    rank, min_energy = job.lora
    with result, progress_bar("merging into LoRA", quiet or as_json) as update:
        report = save_lora(result.task_vector(), result.inputs.base, job.output, rank, min_energy=min_energy,
                           overwrite=job.overwrite, metadata=result.metadata(), seed=job.seed,
                           protect=result.inputs.files(), progress=lambda done, total: update(done, total))
    if as_json:
        echo_json(report.to_json())
    elif not quiet:
        for line in lora_summary(report, job.output):
            click.echo(line)


def _choose_k(job: MergeJob) -> Any:
    from mergekit_dpt.merge.auto import choose_k, load_score

    assert job.auto is not None
    score_spec, candidates = job.auto
    params = {k: v for k, v in job.params.items() if k != "k"}
    scorer = load_score(score_spec, job.options.base, job.inputs)
    return choose_k(job.method, job.options.base, job.inputs, scorer, candidates, **job.arguments(), **params)
