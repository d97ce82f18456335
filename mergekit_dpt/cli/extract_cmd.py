"""``dptmerge extract``: tau = finetuned - base, written as a task-vector file."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

from mergekit_dpt.cli.common import echo_json, input_options, overwrite_flag, progress_bar, quiet_flag

if TYPE_CHECKING:
    from mergekit_dpt.taskvector.options import InputOptions


@click.command("extract")
@click.argument("finetuned", type=click.Path(dir_okay=True))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=True), help="Task-vector file to write.")
@input_options(base_help="The pretrained checkpoint theta_0.", base_required=True, names=False,
               dtype=(["float32", "float64", "bfloat16", "float16", "same"], "float32",
                      "Dtype of the stored vector ('same' keeps each tensor's dtype)."))
@overwrite_flag
@quiet_flag
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def extract(
    finetuned: str,
    output: str,
    options: InputOptions,
    overwrite: bool,
    quiet: bool,
    as_json: bool,
) -> None:
    """Write the task vector FINETUNED - BASE to OUTPUT, one tensor at a time.

    Only floating tensors take part (integer and bool buffers belong to the base). The output's
    metadata marks it as a task vector of BASE, so 'analyze' and 'merge' recognise it and refuse
    a different --base.
    """
    from mergekit_dpt.taskvector.extract import extract as run_extract

    with progress_bar("extracting", quiet) as update:
        summary = run_extract(
            str(options.base), finetuned, output, dtype=options.dtype or "float32", include=options.include,
            exclude=options.exclude, allow_missing=options.allow_missing, allow_nonfinite=options.allow_nonfinite,
            progress=lambda done, total: update(done, total), overwrite=overwrite,
        )
    if as_json:
        echo_json({
            "output": [str(p) for p in summary.output], "tensors": summary.tensors,
            "num_params": summary.num_params, "skipped": summary.skipped,
            "max_abs": summary.max_abs, "norm": summary.norm,
        })
        return
    click.echo(f"wrote {summary.output[0]}: {summary.tensors} tensors, {summary.num_params:,} coordinates, "
               f"|tau| max {summary.max_abs:.4g}, norm {summary.norm:.4g}")
