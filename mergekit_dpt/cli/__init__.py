"""The ``dptmerge`` command group.

One module per command; each is imported only when its command runs, so ``dptmerge --help`` stays
fast. Results go to stdout (``--json`` where offered), progress and warnings to stderr (one
``Warning: ...`` line each). Exit status: 0 success, 1 a user-facing error (``Error: ...``, one line),
2 a usage error, 128 + N after signal N (Ctrl-C, SIGTERM, SIGHUP: the output being written is discarded).
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

import click

from mergekit_dpt.cli import guard
from mergekit_dpt.errors import MergekitDPTError

# name -> (module, attribute, one-line help shown by ``dptmerge --help``)
COMMANDS: dict[str, tuple[str, str, str]] = {
    "inspect": ("mergekit_dpt.cli.inspect_cmd", "inspect", "Show the tensors, groups and metadata of a checkpoint."),
    "extract": ("mergekit_dpt.cli.extract_cmd", "extract", "Write the task vector finetuned - base."),
    "analyze": ("mergekit_dpt.cli.analyze_cmd", "analyze", "Measure skill conflicts between task vectors."),
    "merge": ("mergekit_dpt.cli.merge_cmd", "merge", "Merge checkpoints with a registered method."),
    "methods": ("mergekit_dpt.cli.methods_cmd", "methods", "List and describe the merge methods."),
    "motion": ("mergekit_dpt.cli.motion_cmd", "motion", "Train and evaluate the reference motion model."),
    "demo": ("mergekit_dpt.cli.demo_cmd", "demo", "Run the DPT paper's pipeline on the built-in simulator."),
}


class LazyGroup(click.Group):
    """A click group whose subcommands are imported on first use."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return [name for name in COMMANDS if self._available(name)]

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in COMMANDS:
            return None
        module_name, attr, _ = COMMANDS[cmd_name]
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name == module_name:
                return None
            raise
        command = getattr(module, attr)
        if not isinstance(command, click.Command):
            raise TypeError(f"{module_name}.{attr} is not a click command")
        return command

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, COMMANDS[name][2]) for name in self.list_commands(ctx)]
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)

    def invoke(self, ctx: click.Context) -> Any:
        with guard.clean_warnings(), guard.abort_on_signals():
            try:
                return super().invoke(ctx)
            except MergekitDPTError as exc:
                raise click.ClickException(guard.one_line(str(exc))) from exc
            except OSError as exc:  # an input the OS will not give us (permissions, I/O errors)
                where = f"{exc.filename}: " if exc.filename else ""
                raise click.ClickException(guard.one_line(f"{where}{exc.strerror or exc}")) from exc
            except KeyboardInterrupt as exc:
                message, code = guard.abort_message(exc)
                click.echo(message, err=True)
                ctx.exit(code)

    @staticmethod
    def _available(name: str) -> bool:
        return importlib.util.find_spec(COMMANDS[name][0]) is not None


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(version=None, package_name="mergekit-dpt", prog_name="dptmerge")
def main() -> None:
    """Merge PyTorch checkpoints, analyse skill conflicts, train disjoint task parameters (DPT)."""
