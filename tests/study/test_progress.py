"""Stage progress on stderr: summary lines, timings, the ticking loader, silence when disabled."""

from __future__ import annotations

from rich.console import Console

from mergekit_dpt.study.progress import Reporter, StageHandle, TickingLoader


class Loader:
    def __init__(self) -> None:
        self.epoch = -1

    def __len__(self) -> int:
        return 3

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __iter__(self):  # type: ignore[no-untyped-def]
        return iter(range(3))


def test_stage_prints_a_summary_line_and_records_time() -> None:
    console = Console(record=True, width=200)
    reporter = Reporter(console=console)
    with reporter.stage("pretrain", total=3) as stage:
        stage.advance(info="loss 1")
        stage.summary = "val plan ADE 0.3"
    with reporter.stage("merge", bar=False):
        pass
    text = console.export_text()
    assert "pretrain: val plan ADE 0.3" in text and "merge" in text
    assert set(reporter.timings) == {"pretrain", "merge"}


def test_disabled_reporter_is_silent() -> None:
    console = Console(record=True)
    reporter = Reporter(enabled=False, console=console)
    with reporter.stage("x") as stage:
        stage.advance()
    reporter.line("hello")
    assert console.export_text() == "" and "x" in reporter.timings


def test_ticking_loader_passes_through_and_ticks() -> None:
    ticks: list[int] = []

    class Handle(StageHandle):
        def advance(self, n: int = 1, info: str = "") -> None:
            ticks.append(n)

    inner = Loader()
    loader = TickingLoader(inner, Handle(None, None))
    loader.set_epoch(4)
    assert len(loader) == 3 and list(loader) == [0, 1, 2] and inner.epoch == 4 and ticks == [1, 1, 1]
