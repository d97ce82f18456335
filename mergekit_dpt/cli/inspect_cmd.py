"""``dptmerge inspect``: what a checkpoint holds, read from its headers."""

from __future__ import annotations

from typing import Any

import click

from mergekit_dpt.cli.common import echo_json, stdout_console


def describe(path: str, groups: tuple[str, ...] = ()) -> dict[str, Any]:
    """Tensors, shapes, dtypes, parameter count, layer groups and metadata of a checkpoint."""
    from mergekit_dpt.analysis.groups import GroupRules, assign_groups
    from mergekit_dpt.io import open_checkpoint
    from mergekit_dpt.provenance import read_provenance

    with open_checkpoint(path) as ckpt:
        infos = [ckpt.info(k) for k in ckpt.keys()]
        meta = ckpt.metadata()
        rules = GroupRules.from_strings(groups) if groups else GroupRules.from_metadata(meta)
        group_of, order = assign_groups([i.name for i in infos], rules)
        group_rows: dict[str, dict[str, Any]] = {g: {"name": g, "tensors": 0, "num_params": 0} for g in order}
        aliases = dict(ckpt.aliases)
        stored = [i for i in infos if i.name not in aliases]  # a tied weight counts once
        for info in stored:
            row = group_rows[group_of[info.name]]
            row["tensors"] += 1
            row["num_params"] += info.numel
        group_rows = {g: r for g, r in group_rows.items() if r["tensors"]}
        dtypes: dict[str, int] = {}
        for info in stored:
            key = str(info.dtype).replace("torch.", "")
            dtypes[key] = dtypes.get(key, 0) + info.numel
        return {
            "path": str(ckpt.path),
            "format": ckpt.format,
            "files": [str(f) for f in ckpt.files],
            "num_tensors": len(infos),
            "num_params": ckpt.num_params(),
            "bytes": sum(i.nbytes for i in stored),
            "dtypes": dtypes,
            "aliases": aliases,
            "groups": list(group_rows.values()),
            "group_source": "user" if groups else ("metadata" if rules is not None else "auto"),
            "tensors": [
                {"name": i.name, "shape": list(i.shape), "dtype": str(i.dtype).replace("torch.", ""),
                 "numel": i.numel, "group": group_of[i.name], "tied_to": aliases.get(i.name)}
                for i in infos
            ],
            "provenance": read_provenance(meta),
            "metadata": {k: v for k, v in meta.items() if k != "mergekit_dpt"},
        }


def render(info: dict[str, Any], show_tensors: bool) -> None:
    from rich.table import Table

    console = stdout_console()
    console.print(f"[bold]{info['path']}[/bold]  ({info['format']}, {len(info['files'])} file(s))")
    dtypes = ", ".join(f"{d}: {n:,}" for d, n in info["dtypes"].items())
    console.print(
        f"{info['num_tensors']} tensors, {info['num_params']:,} parameters, {info['bytes']:,} bytes ({dtypes})"
    )
    if info["aliases"]:
        console.print("tied: " + ", ".join(f"{a} -> {c}" for a, c in info["aliases"].items()))
    groups = Table(title=f"layer groups ({info['group_source']})", title_justify="left")
    for col, justify in (("group", "left"), ("tensors", "right"), ("parameters", "right"), ("share", "right")):
        groups.add_column(col, justify=justify)  # type: ignore[arg-type]
    total = max(info["num_params"], 1)
    for g in info["groups"]:
        groups.add_row(g["name"], str(g["tensors"]), f"{g['num_params']:,}", f"{100 * g['num_params'] / total:.1f}%")
    console.print(groups)
    if show_tensors:
        table = Table(title="tensors", title_justify="left")
        for col in ("name", "shape", "dtype", "numel", "group"):
            table.add_column(col, justify="right" if col == "numel" else "left")
        for t in info["tensors"]:
            shape = "x".join(map(str, t["shape"])) or "scalar"
            group = f"(tied to {t['tied_to']})" if t["tied_to"] else t["group"]
            table.add_row(t["name"], shape, t["dtype"], f"{t['numel']:,}", group)
        console.print(table)
    if info["provenance"]:
        prov = info["provenance"]
        console.print(f"provenance: {prov.get('kind', '?')} by mergekit_dpt {prov.get('version', '?')}")
    for key, value in info["metadata"].items():
        console.print(f"metadata {key}: {value if len(value) < 200 else value[:200] + '...'}")


@click.command("inspect")
@click.argument("checkpoint", type=click.Path(dir_okay=True))
@click.option("--json", "as_json", is_flag=True, help="Print a JSON description on stdout.")
@click.option("--tensors/--no-tensors", default=True, show_default=True, help="List every tensor.")
@click.option("--group", "groups", multiple=True, metavar="NAME=REGEX", help="Layer-group rule (repeatable).")
def inspect(checkpoint: str, as_json: bool, tensors: bool, groups: tuple[str, ...]) -> None:
    """Show the tensors, shapes, dtypes, parameter count, layer groups and metadata of CHECKPOINT.

    CHECKPOINT is a .safetensors file, a torch .pt/.pth/.bin/.ckpt file, or a Hugging Face folder.
    Only headers are read.
    """
    info = describe(checkpoint, groups)
    if as_json:
        echo_json(info)
    else:
        render(info, tensors)
