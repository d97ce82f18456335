"""``dptmerge inspect``: what a checkpoint holds, read from its headers.

The rendered summary is bounded whatever the checkpoint: long group tables, tie lists and metadata
are cut with an "... and N more" line (``--json`` gives everything). One pass over the tensors,
linear in their number.
"""

from __future__ import annotations

from typing import Any

import click

from mergekit_dpt.cli.common import echo_json, stdout_console

MAX_GROUP_ROWS = 40  # layer-group rows shown before "... and N more groups"
MAX_TIES = 8  # tied names listed before "(and N more)"
MAX_METADATA = 20  # metadata entries shown before "... and N more"
RICH_TABLE_ROWS = 2_000  # more tensors are listed as plain lines: a rich table takes ~0.5 ms a row
TENSOR_COLUMNS = ("name", "shape", "dtype", "numel", "group")


def describe(path: str, groups: tuple[str, ...] = (), tensors: bool = True,
             group_limit: int | None = None) -> dict[str, Any]:
    """Tensors, shapes, dtypes, parameter count, layer groups and metadata of a checkpoint.

    ``tensors=False`` leaves out the per-tensor rows (``"tensors": []``); ``group_limit`` keeps the
    first group rows and sums the rest into ``"groups_more"`` (``{"groups", "tensors", "num_params"}``).
    Both keep ``inspect --no-tensors`` of a million-tensor header lean.
    """
    from mergekit_dpt.groups import GroupRules, assign_groups
    from mergekit_dpt.io import open_checkpoint
    from mergekit_dpt.provenance import read_provenance

    with open_checkpoint(path) as ckpt:
        keys = ckpt.keys()
        meta = ckpt.metadata()
        rules = GroupRules.from_strings(groups) if groups else GroupRules.from_metadata(meta)
        group_of, order = assign_groups(keys, rules)
        aliases = dict(ckpt.aliases)
        stored = [ckpt.info(k) for k in keys if k not in aliases]  # a tied weight counts once
        group_rows, more = _group_rows(stored, group_of, order, group_limit)
        dtypes: dict[str, int] = {}
        for info in stored:
            name = _dtype_name(info.dtype)
            dtypes[name] = dtypes.get(name, 0) + info.numel
        return {
            "path": str(ckpt.path),
            "format": ckpt.format,
            "files": [str(f) for f in ckpt.files],
            "num_tensors": len(keys),
            "num_params": ckpt.num_params(),
            "bytes": sum(info.nbytes for info in stored),
            "dtypes": dtypes,
            "aliases": aliases,
            "groups": group_rows,
            **({"groups_more": more} if more else {}),
            "group_source": "user" if groups else ("metadata" if rules is not None else "auto"),
            "tensors": [_tensor_row(ckpt.info(k), group_of[k], aliases.get(k)) for k in keys] if tensors else [],
            "provenance": read_provenance(meta),
            "metadata": {k: v for k, v in meta.items() if k != "mergekit_dpt"},
        }


def _group_rows(stored: list[Any], group_of: dict[str, str], order: list[str],
                limit: int | None) -> tuple[list[dict[str, Any]], dict[str, int] | None]:
    """Rows ``{"name", "tensors", "num_params"}`` of the non-empty groups in ``order``, the first ``limit``
    of them, and the rest summed (or None). One pass over the tensors."""
    tensors: dict[str, int] = dict.fromkeys(order, 0)
    params: dict[str, int] = dict.fromkeys(order, 0)
    for info in stored:
        group = group_of[info.name]
        tensors[group] += 1
        params[group] += info.numel
    present = [g for g in order if tensors[g]]
    shown = present if limit is None else present[:limit]
    rows = [{"name": g, "tensors": tensors[g], "num_params": params[g]} for g in shown]
    rest = present[len(shown):]
    if not rest:
        return rows, None
    return rows, {"groups": len(rest), "tensors": sum(tensors[g] for g in rest),
                  "num_params": sum(params[g] for g in rest)}


def _dtype_name(dtype: Any) -> str:
    return str(dtype).replace("torch.", "")


def _tensor_row(info: Any, group: str, tied_to: str | None) -> dict[str, Any]:
    return {"name": info.name, "shape": list(info.shape), "dtype": _dtype_name(info.dtype), "numel": info.numel,
            "group": group, "tied_to": tied_to}


def render(info: dict[str, Any], show_tensors: bool) -> None:
    """Print the summary; names from the file are never read as rich markup (``[/x]`` is a valid name)."""
    from rich.markup import escape
    from rich.table import Table

    console = stdout_console()
    console.print(f"[bold]{escape(info['path'])}[/bold]  ({info['format']}, {len(info['files'])} file(s))")
    dtypes = ", ".join(f"{d}: {n:,}" for d, n in info["dtypes"].items())
    console.print(
        f"{info['num_tensors']} tensors, {info['num_params']:,} parameters, {info['bytes']:,} bytes ({dtypes})"
    )
    if info["aliases"]:
        ties = [f"{a} -> {c}" for a, c in info["aliases"].items()]
        more = f" (and {len(ties) - MAX_TIES:,} more)" if len(ties) > MAX_TIES else ""
        console.print("tied: " + ", ".join(ties[:MAX_TIES]) + more, markup=False)
    groups = Table(title=f"layer groups ({info['group_source']})", title_justify="left")
    for col, justify in (("group", "left"), ("tensors", "right"), ("parameters", "right"), ("share", "right")):
        groups.add_column(col, justify=justify)  # type: ignore[arg-type]
    total = max(info["num_params"], 1)
    for g in info["groups"][:MAX_GROUP_ROWS]:
        share = f"{100 * g['num_params'] / total:.1f}%"
        groups.add_row(escape(g["name"]), str(g["tensors"]), f"{g['num_params']:,}", share)
    rest = info.get("groups_more")
    if rest:
        groups.add_row(f"... and {rest['groups']:,} more groups", f"{rest['tensors']:,}", f"{rest['num_params']:,}",
                       f"{100 * rest['num_params'] / total:.1f}%")
    console.print(groups)
    if show_tensors:
        _render_tensors(console, info["tensors"])
    if info["provenance"]:
        prov = info["provenance"]
        console.print(f"provenance: {prov.get('kind', '?')} by mergekit_dpt {prov.get('version', '?')}", markup=False)
    entries = list(info["metadata"].items())
    for key, value in entries[:MAX_METADATA]:
        console.print(f"metadata {key}: {value if len(value) < 200 else value[:200] + '...'}", markup=False)
    if len(entries) > MAX_METADATA:
        console.print(f"... and {len(entries) - MAX_METADATA:,} more metadata entries (see --json)")


def _render_tensors(console: Any, rows: list[dict[str, Any]]) -> None:
    """A rich table, or for more than :data:`RICH_TABLE_ROWS` tensors plain aligned lines (linear time)."""
    from rich.markup import escape
    from rich.table import Table

    cells = [_tensor_cells(t) for t in rows]
    if len(cells) > RICH_TABLE_ROWS:
        click.echo("tensors")
        lines = aligned_lines(TENSOR_COLUMNS, cells, right={3})
        for start in range(0, len(lines), 10_000):
            click.echo("\n".join(lines[start : start + 10_000]))
        return
    table = Table(title="tensors", title_justify="left")
    for col in TENSOR_COLUMNS:
        table.add_column(col, justify="right" if col == "numel" else "left")
    for row in cells:
        table.add_row(*map(escape, row))
    console.print(table)


def _tensor_cells(t: dict[str, Any]) -> tuple[str, ...]:
    shape = "x".join(map(str, t["shape"])) or "scalar"
    group = f"(tied to {t['tied_to']})" if t["tied_to"] else t["group"]
    return t["name"], shape, t["dtype"], f"{t['numel']:,}", group


def aligned_lines(header: tuple[str, ...], rows: list[tuple[str, ...]], right: set[int]) -> list[str]:
    """``header`` and ``rows`` as lines of columns padded to a common width (``right``: right-aligned)."""
    widths = [max(len(header[i]), *(len(r[i]) for r in rows)) for i in range(len(header))]

    def line(cells: tuple[str, ...]) -> str:
        padded = (c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
        return "  ".join(padded).rstrip()

    return [line(header), *map(line, rows)]


def render_adapter(info: dict[str, Any], show_modules: bool) -> None:
    """Print an adapter's config and (``show_modules``) the base tensors it adapts."""
    from rich.markup import escape
    from rich.table import Table

    console = stdout_console()
    config = info["config"]
    console.print(f"[bold]{escape(info['path'])}[/bold]  (PEFT {config.get('peft_type') or 'LORA'} adapter, "
                  f"{info['variant']}, {info['num_params']:,} stored parameters)")
    for key in ("r", "lora_alpha", "target_modules", "modules_to_save", "rank_pattern", "alpha_pattern", "bias",
                "fan_in_fan_out", "base_model_name_or_path"):
        value = config.get(key)
        if value not in (None, {}, [], False) or key in ("r", "lora_alpha"):
            console.print(f"{key}: {value}", markup=False)
    console.print(f"adapts {len(info['modules'])} base tensor(s)", markup=False)
    if not show_modules:
        return
    table = Table(title="adapted base tensors", title_justify="left")
    for col in ("base tensor", "kind", "rank", "scale"):
        table.add_column(col, justify="right" if col in ("rank", "scale") else "left")
    for row in info["modules"]:
        scale = "" if row["scale"] is None else f"{row['scale']:.4g}"
        table.add_row(escape(row["base_tensor"]), row["kind"], str(row["rank"] or ""), scale)
    console.print(table)


@click.command("inspect")
@click.argument("checkpoint", type=click.Path(dir_okay=True))
@click.option("--json", "as_json", is_flag=True, help="Print a JSON description on stdout.")
@click.option("--tensors/--no-tensors", default=True, show_default=True, help="List every tensor.")
@click.option("--group", "groups", multiple=True, metavar="NAME=REGEX", help="Layer-group rule (repeatable).")
def inspect(checkpoint: str, as_json: bool, tensors: bool, groups: tuple[str, ...]) -> None:
    """Show the tensors, shapes, dtypes, parameter count, layer groups and metadata of CHECKPOINT.

    CHECKPOINT is a .safetensors file, a torch .pt/.pth/.bin/.ckpt file, or a Hugging Face folder.
    Only headers are read. The layer-group table shows the first 40 groups; --json lists all.
    For a PEFT adapter (folder or weight file), its config (rank, alpha, variant, targets) and the
    base tensors it adapts are shown instead.
    """
    from mergekit_dpt.adapters import is_adapter

    if is_adapter(checkpoint):
        from mergekit_dpt.adapters.describe import describe_adapter

        info = describe_adapter(checkpoint)
        if as_json:
            echo_json(info)
        else:
            render_adapter(info, tensors)
        return
    if as_json:
        echo_json(describe(checkpoint, groups))
    else:
        render(describe(checkpoint, groups, tensors=tensors, group_limit=MAX_GROUP_ROWS), tensors)
