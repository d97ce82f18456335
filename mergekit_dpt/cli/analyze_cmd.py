"""``dptmerge analyze``: skill conflicts between task vectors (Overlap(K), layer-group categories)."""

from __future__ import annotations

from typing import TYPE_CHECKING

import click

from mergekit_dpt.cli.common import echo_json, input_options, progress_bar, quiet_flag, stdout_console

if TYPE_CHECKING:
    from mergekit_dpt.taskvector.options import InputOptions


@click.command("analyze")
@click.argument("inputs", nargs=-1, required=True, type=click.Path(dir_okay=True))
@click.option("--k", "k_list", default="1,10,25,50", show_default=True, metavar="K1,K2,...",
              help="Mask ratios in percent, each in (0, 100].")
@click.option("--scope", type=click.Choice(["global", "group", "tensor"]), default="global", show_default=True,
              help="Where the top-K% is taken: the whole model (the paper), each layer group, or each tensor.")
@click.option("--rule", type=click.Choice(["exact_count", "exact_ge", "strict_gt", "ties_reference"]),
              default="exact_count", show_default=True, help="Top-k tie semantics (exactly k kept by default).")
@click.option("--group", "groups", multiple=True, metavar="NAME=REGEX",
              help="Layer-group rule, repeatable, first match wins; unmatched tensors go to 'other'.")
@click.option("--count-zeros", is_flag=True,
              help="Let coordinates a task left at exactly zero be active when K exceeds its non-zero share.")
@input_options(base_help="Inputs are fine-tuned checkpoints of this base.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as JSON on stdout.")
@click.option("--plot", type=click.Path(dir_okay=False), help="Save stacked group bars and the Overlap(K) curve.")
@click.option("--device", default="cpu", show_default=True, metavar="cpu|cuda|cuda:N",
              help="Where keys, masks and histograms are computed (counts identical to the CPU's).")
@quiet_flag
def analyze(
    inputs: tuple[str, ...],
    options: InputOptions,
    k_list: str,
    scope: str,
    rule: str,
    groups: tuple[str, ...],
    count_zeros: bool,
    as_json: bool,
    plot: str | None,
    device: str,
    quiet: bool,
) -> None:
    """Measure how the parameter regions of two or more tasks collide.

    INPUTS are task vectors (from 'dptmerge extract'), or fine-tuned checkpoints when --base is
    given (their vectors are computed on the fly, never written). For each K, every task's
    top-K% coordinates by |tau| form its activation mask; Overlap(K) is the intersection over the
    union of the masks, and each layer group is split into task-only, conflict and not-activated.
    """
    from mergekit_dpt.analysis import analyze as run_analyze
    from mergekit_dpt.analysis import parse_k_list
    from mergekit_dpt.devices import parse_device
    from mergekit_dpt.errors import ParameterError
    from mergekit_dpt.taskvector.loading import parse_names

    if len(inputs) < 2:
        raise click.UsageError("give at least two inputs to compare")
    percents = parse_k_list(k_list)
    parse_device(device)  # an unavailable device: exit 1 before any file is read
    task_names = parse_names(options.names, len(inputs))
    if plot is not None:
        from mergekit_dpt.analysis.plot import require_matplotlib

        require_matplotlib()
        from pathlib import Path

        from mergekit_dpt.io.owned_files import check_owned

        check_owned(Path(plot))  # refused before the analysis runs, not after
    with progress_bar("analysing", quiet) as update:
        progress = lambda stage, done, total: update(done, total, stage)  # noqa: E731
        report = run_analyze(None, list(inputs), k=percents, scope=scope, rule=rule, groups=list(groups),
                             count_zeros=count_zeros, device=device,
                             options=options.replace(names=task_names, progress=progress))
    if plot is not None:
        from mergekit_dpt.analysis.plot import plot_report

        try:
            plot_report(report, plot)
        except (OSError, ValueError) as exc:
            raise ParameterError(f"cannot write the plot {plot}: {exc}") from exc
    if as_json:
        echo_json(report.to_json())
    else:
        from mergekit_dpt.analysis.render import render_report

        render_report(report, stdout_console())
        if plot is not None:
            click.echo(f"plot written to {plot}")
