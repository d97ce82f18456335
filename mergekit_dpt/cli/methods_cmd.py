"""``dptmerge methods list`` and ``dptmerge methods show NAME``: the registry, from its schemas."""

from __future__ import annotations

import click

from mergekit_dpt.cli.common import echo_json, stdout_console


@click.group("methods")
def methods() -> None:
    """List and describe the merge methods (built-in and plugins)."""


@methods.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print the methods as JSON on stdout.")
def list_methods(as_json: bool) -> None:
    """Every registered method with a one-line summary."""
    from mergekit_dpt.merge.registry import default_registry

    specs = default_registry().specs()
    if as_json:
        echo_json([{"name": s.name, "summary": s.summary, "reference": s.reference} for s in specs])
        return
    from rich.table import Table

    table = Table(box=None, show_header=True, header_style="bold")
    table.add_column("method")
    table.add_column("what it does")
    for spec in specs:
        table.add_row(spec.name, spec.summary)
    stdout_console().print(table)


@methods.command("show")
@click.argument("name")
@click.option("--json", "as_json", is_flag=True, help="Print the method as JSON on stdout.")
def show(name: str, as_json: bool) -> None:
    """The parameters (type, default, range), defaults and reference of method NAME."""
    from mergekit_dpt.merge.params import describe
    from mergekit_dpt.merge.registry import get_method

    spec = get_method(name)
    rows = describe(spec.params)
    facts = {"needs_base": spec.needs_base, "uses_seed": spec.uses_seed}
    if as_json:
        echo_json({"name": spec.name, "summary": spec.summary, "reference": spec.reference, **facts,
                   "parameters": rows})
        return
    from rich.table import Table

    console = stdout_console()
    console.print(f"[bold]{spec.name}[/bold]: {spec.summary}")
    console.print(f"reference: {spec.reference}")
    if not spec.needs_base:
        console.print("--base is optional: without it the first input is the reference point")
    if spec.uses_seed:
        console.print("random: draws depend on --seed, the tensor name and the task")
    table = Table(box=None, show_header=True, header_style="bold")
    for column in ("parameter", "type", "default", "allowed", "meaning"):
        table.add_column(column)
    for row in rows:
        table.add_row(row["name"], row["type"], str(row["default"]), row["range"], row["help"])
    console.print(table)
