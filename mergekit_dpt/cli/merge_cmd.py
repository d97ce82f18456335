"""``dptmerge merge``: merge checkpoints with a registered method, streamed tensor by tensor."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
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
@overwrite_flag
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="torch threads. The work is chunked and memory-bound; one thread avoids oversubscription.")
@quiet_flag
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def merge(inputs: tuple[str, ...], method: str | None, options: InputOptions, output: str | None,
          recipe: str | None, k: str | None, k_candidates: str | None, score: str | None, lam: float | None,
          weights: str | None, params: tuple[str, ...], masks: tuple[str, ...], seed: int | None,
          max_shard_size: str | None, overwrite: bool, threads: int, quiet: bool, as_json: bool) -> None:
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

    torch.set_num_threads(threads)
    base, dtype, task_vectors, include, exclude = (options.base, options.dtype, options.task_vectors,
                                                   options.include, options.exclude)
    names = str(options.names) if options.names is not None else None
    allow_missing, allow_nonfinite = options.allow_missing, options.allow_nonfinite
    raw: dict[str, Any] = dict(_pairs(params, "-p/--param", "KEY=VALUE"))
    for flag, key, value in (("--k", "k", k), ("--lambda", "lambda", lam)):
        if value is not None:
            if key in raw:
                raise click.BadParameter(f"give {key} either as {flag} or as -p {key}=...", param_hint=flag)
            raw[key] = value
    mask_map = _pairs(masks, "--mask", "TASK=FILE")
    if recipe is not None:
        if inputs or method or base:
            raise click.UsageError("--recipe gives the method, the base and the inputs; do not repeat them")
        job = _from_recipe(recipe, raw, output, dtype, seed, max_shard_size, mask_map, weights, names)
    else:
        if not method or not inputs:
            raise click.UsageError("give --method and at least one input (or --recipe FILE)")
        job = {"method": method, "base": base, "inputs": list(inputs), "params": raw, "weights": weights,
               "names": names.split(",") if names else None, "masks": mask_map, "output": output,
               "seed": seed or 0, "dtype": dtype or "same", "max_shard_size": max_shard_size}
    if not job["output"]:
        raise click.UsageError("give the output path with -o/--output")
    job["params"] = _per_input(job["params"], job["method"], job["names"], job["inputs"])
    auto = job["params"].get("k") == "auto"
    if auto and score is None:
        raise click.UsageError("--k auto needs --score MODULE:FUNCTION (or --score motion)")
    if not auto and (score is not None or k_candidates is not None):
        raise click.UsageError("--score and --k-candidates only go with --k auto")
    if auto:
        from mergekit_dpt.merge.auto import parse_candidates

        parse_candidates(k_candidates)  # validated before any file is read
    job["auto"] = (score, k_candidates) if auto else None
    job["allow_nonfinite"] = allow_nonfinite or bool(job.get("allow_nonfinite", False))
    job["overwrite"] = overwrite  # never from a recipe: a shared recipe must not replace a user's files
    _run(job, task_vectors or job.pop("task_vectors", False), include or job.pop("include", None),
         exclude or job.pop("exclude", None), allow_missing or job.pop("allow_missing", False), quiet, as_json)


def _per_input(params: dict[str, Any], method: Any, names: list[str] | None, inputs: list[str]) -> dict[str, Any]:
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


def _from_recipe(path: str, raw: dict[str, Any], output: str | None, dtype: str | None, seed: int | None,
                 max_shard_size: str | None, masks: dict[str, str], weights: str | None,
                 names: str | None) -> dict[str, Any]:
    from mergekit_dpt.merge.recipes import load_recipe

    r = load_recipe(path)
    opts = r.options
    return {
        "method": r.method, "base": r.base, "inputs": r.inputs, "params": {**r.params, **raw},
        "weights": weights if weights is not None else r.weights,
        "names": names.split(",") if names else r.names, "masks": {**r.masks, **masks},
        "output": output or opts.get("output"), "seed": seed if seed is not None else opts.get("seed", 0),
        "dtype": dtype or opts.get("dtype", "same"), "max_shard_size": max_shard_size or opts.get("max_shard_size"),
        "include": opts.get("include"), "exclude": opts.get("exclude"),
        "allow_missing": bool(opts.get("allow_missing", False)), "task_vectors": bool(opts.get("task_vectors", False)),
        "allow_nonfinite": bool(opts.get("allow_nonfinite", False)),
    }


def _run(job: dict[str, Any], task_vectors: bool, include: str | None, exclude: str | None, allow_missing: bool,
         quiet: bool, as_json: bool) -> None:
    from mergekit_dpt.merge.api import merge as run_merge

    chosen = None
    if job.get("auto"):
        chosen = _choose_k(job, task_vectors, include, exclude, allow_missing)
        job["params"]["k"] = chosen.best
    result = run_merge(job["method"], job["base"], job["inputs"], names=job["names"], weights=job["weights"],
                       masks=job["masks"], seed=job["seed"], dtype=job["dtype"], task_vectors=task_vectors,
                       allow_missing=allow_missing, include=include, exclude=exclude,
                       allow_nonfinite=job["allow_nonfinite"], **job["params"])
    with result, _progress(quiet or as_json) as progress:
        summary = result.save(job["output"], max_shard_size=job["max_shard_size"], progress=progress,
                              overwrite=job["overwrite"])
    if as_json:
        payload = summary.to_json()
        if chosen is not None:
            payload["auto_k"] = chosen.to_json()
        echo_json(payload)
        return
    if chosen is not None:
        ranked = ", ".join(f"K={k:g}%: {s:.4g}" for k, s in chosen.scores.items())
        click.echo(f"--k auto chose K = {chosen.best:g}% (validation score, lower is better: {ranked})")
    click.echo(f"merged {summary.tensors_merged} tensors ({summary.num_params:,} parameters) with "
               f"{summary.method} into {summary.output[0] if len(summary.output) == 1 else job['output']} "
               f"in {summary.seconds:.2f} s")


def _choose_k(job: dict[str, Any], task_vectors: bool, include: str | None, exclude: str | None,
              allow_missing: bool) -> Any:
    from mergekit_dpt.merge.auto import choose_k, load_score

    score_spec, candidates = job["auto"]
    params = {k: v for k, v in job["params"].items() if k != "k"}
    if score_spec == "motion" or score_spec.startswith("motion:"):  # the bundled motion model's validation error
        from mergekit_dpt.motion.scoring import merge_scorer

        scorer = merge_scorer(job["base"], job["inputs"], split=score_spec.partition(":")[2] or "val")
    else:
        scorer = load_score(score_spec)
    return choose_k(job["method"], job["base"], job["inputs"], scorer, candidates, names=job["names"],
                    weights=job["weights"], masks=job["masks"], seed=job["seed"], dtype=job["dtype"],
                    task_vectors=task_vectors, allow_missing=allow_missing, include=include, exclude=exclude,
                    **params)
