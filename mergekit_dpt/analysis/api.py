"""``mergekit_dpt.analyze``: the Python face of ``dptmerge analyze``."""

from __future__ import annotations

import os
from collections.abc import Sequence

import torch

from mergekit_dpt.analysis.chunks import ChunkedSource, Piece, piece_map, plan_pieces
from mergekit_dpt.analysis.fused import fused_counts
from mergekit_dpt.analysis.overlap import (
    MAX_TASKS,
    SCOPES,
    Progress,
    _Counts,
    build_results,
    cosine_matrix,
    count_masks,
    selection_thresholds,
    thresholds_for,
)
from mergekit_dpt.analysis.report import AnalysisReport
from mergekit_dpt.analysis.single import single_counts
from mergekit_dpt.checks import check_choice
from mergekit_dpt.devices import parse_device
from mergekit_dpt.errors import ParameterError, split_items
from mergekit_dpt.groups import GroupRules, assign_groups
from mergekit_dpt.select import TieRule, check_percent, scope_sizes
from mergekit_dpt.taskvector import TaskVector
from mergekit_dpt.taskvector.loading import PathLike, load_inputs, metadata_of
from mergekit_dpt.taskvector.options import InputOptions, resolve
from mergekit_dpt.taskvector.source import VectorSource

DEFAULT_K = (1.0, 10.0, 25.0, 50.0)
_Thresholds = list[dict[int, list[float | None]]]  # per task: scope -> per K


def parse_k_list(values: str | Sequence[float]) -> list[float]:
    """``"1,10,25,50"`` or a sequence, validated to (0, 100], sorted, de-duplicated."""
    if isinstance(values, str):
        try:
            items = [float(v) for v in split_items(values, "--k")]
        except ValueError:
            raise ParameterError(
                f"--k expects comma-separated percentages such as 1,10,25,50, got {values!r}"
            ) from None
    else:
        items = [float(v) for v in values]
    if not items:
        raise ParameterError("--k needs at least one percentage")
    for v in items:
        check_percent(v)
    return sorted(set(items))


def analyze(
    base: PathLike | None,
    inputs: Sequence[PathLike | TaskVector],
    *,
    names: Sequence[str] | None = None,
    k: Sequence[float] | str = DEFAULT_K,
    scope: str = "global",
    rule: TieRule | str = TieRule.EXACT_COUNT,
    groups: Sequence[str] | GroupRules | None = None,
    include: str | None = None,
    exclude: str | None = None,
    allow_missing: bool = False,
    allow_nonfinite: bool = False,
    task_vectors: bool = False,
    progress: Progress | None = None,
    method: str = "auto",
    count_zeros: bool = False,
    options: InputOptions | None = None,
    device: str | torch.device | None = None,
) -> AnalysisReport:
    """Skill-conflict analysis of two or more task vectors (or fine-tuned checkpoints of ``base``).

    The arguments come in the order of :func:`mergekit_dpt.merge.merge` and ``extract``: the base
    (None for task vectors), then the inputs.

    Returns an :class:`~mergekit_dpt.analysis.report.AnalysisReport` with Overlap(K) for every K,
    per-group category counts, pairwise overlaps with sign agreement, and cosine similarities.
    ``method``: ``"auto"`` (for two large float32 task vectors one read of every input after a small
    sample, :mod:`mergekit_dpt.analysis.single`; else two streaming passes when the threshold buckets
    are small, else three), ``"fused"`` or ``"three_pass"`` (the results are identical). A coordinate a
    task left at exactly zero is never active unless ``count_zeros`` (so a mask may hold fewer than k coordinates when K
    exceeds the task's non-zero share, as for DPT materials). ``options``: the input options as one
    :class:`~mergekit_dpt.taskvector.options.InputOptions` (as the CLI builds it), instead of the keywords.
    ``device``: where the keys, masks and histograms are computed, ``cpu`` (default), ``cuda`` or
    ``cuda:N``; every count and threshold is the CPU's exactly, cosines and norms agree within 1e-6.
    """
    opts = resolve(options, base=base, names=names, include=include, exclude=exclude, allow_missing=allow_missing,
                   allow_nonfinite=allow_nonfinite, task_vectors=task_vectors, progress=progress)
    if isinstance(inputs, (str, os.PathLike)) or (base is not None and not isinstance(base, (str, os.PathLike))
                                                     and isinstance(base, Sequence)):
        raise ParameterError("analyze(base, inputs): the base comes first (None for task vectors), then the "
                             "list of inputs")
    if len(inputs) < 2:
        raise ParameterError("analyze needs at least two task vectors (or fine-tuned checkpoints with --base)")
    if len(inputs) > MAX_TASKS:
        raise ParameterError(f"analyze takes at most {MAX_TASKS} task vectors at once, got {len(inputs)}; "
                             "analyse them in smaller sets")
    check_choice(scope, SCOPES, "--scope")
    check_choice(method, ("auto", "fused", "three_pass"), "analysis method")
    percents = parse_k_list(k)
    tie_rule = TieRule.parse(rule)
    where = parse_device(device)
    loaded = load_inputs(inputs, **opts.reading())
    rules, group_source = _rules(groups, loaded)
    group_of, order = assign_groups(loaded.keys, rules)
    scope_of = _scope_ids(loaded.keys, group_of, order, scope)
    sources = [VectorSource(v.vector, loaded.keys, label=v.label, finite=not opts.allow_nonfinite, device=where,
                            base=loaded.base) for v in loaded.vectors]
    pieces = plan_pieces(loaded.keys, sources[0].numel, whole_tensors=scope == "tensor")
    chunked = [ChunkedSource(s, pieces) for s in sources]
    unchecked = [VectorSource(v.vector, loaded.keys, label=v.label, finite=False, device=where, base=loaded.base)
                 for v in loaded.vectors]  # for the one-read path, which checks the values itself
    try:
        counts, thresholds = _count(chunked, unchecked, pieces, piece_map(pieces, group_of),
                                    piece_map(pieces, scope_of), scope, method, percents, tie_rule, opts.progress,
                                    count_zeros, not opts.allow_nonfinite)
    finally:
        for source in chunked:
            source.close()
    tasks = [v.name for v in loaded.vectors]
    cos, norms = cosine_matrix(counts.dots)
    return AnalysisReport(
        tasks=tasks,
        num_params=sum(counts.sizes.values()),
        scope=scope,
        rule=tie_rule.value,
        group_source=group_source,
        group_order=[g for g in order if g in counts.sizes],
        results=build_results(counts, tasks, percents, order, thresholds, scope),
        cosine=cos,
        norms=dict(zip(tasks, norms)),
        skipped=loaded.skipped,
        inputs=[v.label for v in loaded.vectors],
        zeros_active=count_zeros,
    )


def _count(sources: Sequence[ChunkedSource], unchecked: Sequence[VectorSource], pieces: Sequence[Piece],
           group_of: dict[str, str], scope_of: dict[str, int], scope: str, method: str, percents: Sequence[float],
           rule: TieRule, progress: Progress | None, count_zeros: bool, finite: bool) -> tuple[_Counts, _Thresholds]:
    """Counts and thresholds over the pieces: one read when a sample brackets every threshold (two large
    task vectors), else two passes when the threshold buckets are small, else three. ``unchecked``: the
    inputs as sources that do not check finiteness (the one-read path checks the values it counts)."""
    labels = [p.label for p in pieces]
    sizes = scope_sizes(sources[0], scope_of)
    fused = None
    if scope != "tensor" and method == "auto":
        single = [ChunkedSource(u, pieces) for u in unchecked]
        try:
            fused = single_counts(single, labels, group_of, scope_of, sizes, percents, rule, progress, count_zeros,
                                  finite, unchecked)
        finally:
            for source in single:
                source.close()
    if fused is None and scope != "tensor" and method in ("auto", "fused"):
        fused = fused_counts(sources, labels, group_of, scope_of, sizes, percents, rule, progress, count_zeros,
                             finite=finite)
    if fused is None and method == "fused":
        raise ParameterError("the two-pass analysis cannot run on these inputs (too many ties in a threshold "
                             "bucket, too many tasks, or the per-tensor scope); use method='auto'")
    if fused is not None:
        return fused
    selections = thresholds_for(sources, percents, scope, scope_of, sizes, rule)
    counts = count_masks(sources, labels, group_of, scope_of, percents, selections, rule, progress, count_zeros)
    return counts, selection_thresholds(selections)


def _rules(groups: Sequence[str] | GroupRules | None, loaded: object) -> tuple[GroupRules | None, str]:
    if isinstance(groups, GroupRules):
        return groups, "user"
    if groups:
        return GroupRules.from_strings(groups), "user"
    stored = GroupRules.from_metadata(metadata_of(loaded))  # type: ignore[arg-type]
    if stored is not None:
        return stored, "metadata"
    return None, "auto"


def _scope_ids(keys: Sequence[str], group_of: dict[str, str], order: Sequence[str], scope: str) -> dict[str, int]:
    if scope == "group":
        index = {g: i for i, g in enumerate(order)}
        return {k: index[group_of[k]] for k in keys}
    if scope == "tensor":
        return {k: i for i, k in enumerate(keys)}
    return dict.fromkeys(keys, 0)
