"""``dptmerge extract``: tau = finetuned - base, written as a task-vector file, or with ``--to-lora RANK``
as a PEFT LoRA adapter folder. FINETUNED may also be a PEFT adapter of BASE."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

from mergekit_dpt.cli.common import echo_json, input_options, overwrite_flag, progress_bar, quiet_flag

if TYPE_CHECKING:
    from mergekit_dpt.taskvector.options import InputOptions


@click.command("extract")
@click.argument("finetuned", type=click.Path(dir_okay=True))
@click.option("-o", "--output", required=True, type=click.Path(dir_okay=True),
              help="Task-vector file to write (with --to-lora: the adapter folder).")
@input_options(base_help="The pretrained checkpoint theta_0.", base_required=True, names=False,
               dtype=(["float32", "float64", "bfloat16", "float16", "same"], "float32",
                      "Dtype of the stored vector ('same' keeps each tensor's dtype)."))
@click.option("--to-lora", "to_lora", type=click.IntRange(min=1), metavar="RANK",
              help="Write a PEFT LoRA adapter folder of this rank (truncated SVD per 2-D tensor) instead.")
@click.option("--lora-min-energy", type=click.FloatRange(0.0, 1.0, min_open=True), metavar="SHARE",
              help="With --to-lora: per tensor, the smallest rank <= RANK keeping this share of sum(s_i^2).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the randomized SVD (--to-lora).")
@overwrite_flag
@quiet_flag
@click.option("--json", "as_json", is_flag=True, help="Print a JSON summary on stdout.")
def extract(
    finetuned: str,
    output: str,
    options: InputOptions,
    to_lora: int | None,
    lora_min_energy: float | None,
    seed: int,
    overwrite: bool,
    quiet: bool,
    as_json: bool,
) -> None:
    """Write the task vector FINETUNED - BASE to OUTPUT, one tensor at a time.

    Only floating tensors take part (integer and bool buffers belong to the base). The output's
    metadata marks it as a task vector of BASE, so 'analyze' and 'merge' recognise it and refuse
    a different --base. FINETUNED may be a PEFT LoRA adapter of BASE (its deltas are written).

    With --to-lora RANK, OUTPUT is a PEFT adapter folder (adapter_config.json +
    adapter_model.safetensors) that peft.PeftModel.from_pretrained loads onto BASE: 2-D weights get
    LoRA factors of their best rank-RANK approximation; changed embeddings, norms and other tensors
    go to modules_to_save when their module can be saved whole, else they are left out (listed).
    """
    from mergekit_dpt.taskvector.extract import extract as run_extract

    if lora_min_energy is not None and to_lora is None:
        raise click.UsageError("--lora-min-energy needs --to-lora RANK (the largest rank allowed)")
    if to_lora is not None:
        _extract_lora(finetuned, output, options, to_lora, lora_min_energy, seed, overwrite, quiet, as_json)
        return
    with progress_bar("extracting", quiet) as update:
        summary = run_extract(str(options.base), finetuned, output, overwrite=overwrite,
                              options=options.replace(progress=lambda done, total: update(done, total)))
    if as_json:
        echo_json({
            "output": [str(p) for p in summary.output], "tensors": summary.tensors,
            "num_params": summary.num_params, "skipped": summary.skipped,
            "max_abs": summary.max_abs, "norm": summary.norm,
        })
    elif not quiet:
        click.echo(f"wrote {summary.output[0]}: {summary.tensors} tensors, {summary.num_params:,} coordinates, "
                   f"|tau| max {summary.max_abs:.4g}, norm {summary.norm:.4g}")


def _extract_lora(finetuned: str, output: str, options: InputOptions, rank: int, min_energy: float | None,
                  seed: int, overwrite: bool, quiet: bool, as_json: bool) -> None:
    from mergekit_dpt.cli.common import lora_summary
    from mergekit_dpt.taskvector.extract import extract_lora

    if options.dtype not in (None, "float32"):
        raise click.UsageError("--dtype does not apply to --to-lora (LoRA factors are written in float32)")
    with progress_bar("extracting LoRA", quiet) as update:
        report = extract_lora(str(options.base), finetuned, output, rank, min_energy=min_energy, seed=seed,
                              overwrite=overwrite, options=options.replace(
                                  dtype=None, progress=lambda done, total: update(done, total)))
    if as_json:
        echo_json(report.to_json())
    elif not quiet:
        for line in lora_summary(report, output):
            click.echo(line)
