"""``MethodSpec.cpu_only``: a method that builds CPU tensors declares it; the engine then gives its
combine CPU tensors off the CPU device. No error text decides anything (no quiet fallback)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import pytest
import torch

from mergekit_dpt.merge import engine, merge
from mergekit_dpt.merge.context import TensorStats
from mergekit_dpt.merge.spec import MethodSpec
from tests.helpers import perturb, random_model


@dataclass(frozen=True)
class NoParams:
    pass


SEEN: list[tuple[str, int]] = []


def host_sum(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
             params: NoParams, stats: TensorStats) -> torch.Tensor:
    SEEN.append((deltas[0].device.type, len(stats.masks)))
    return deltas[0] + deltas[1] * torch.tensor(weights[1])  # a CPU tensor of its own


def refuses(base: torch.Tensor | None, deltas: Sequence[torch.Tensor], weights: tuple[float, ...],
            params: NoParams, stats: TensorStats) -> torch.Tensor:
    raise RuntimeError("Expected all tensors to be on the same device")


def _spec(combine: object, cpu_only: bool) -> MethodSpec:
    return MethodSpec("plugin_sum", "a plugin", "test", NoParams, combine, cpu_only=cpu_only)  # type: ignore[arg-type]


@pytest.fixture
def off_the_cpu(monkeypatch: pytest.MonkeyPatch) -> None:
    """The engine believes its device is not the CPU (tensors stay on the CPU: no GPU is needed)."""
    monkeypatch.setattr(engine, "is_cpu", lambda device: False)


def test_a_cpu_only_method_runs_its_combine_on_cpu_tensors_and_is_recorded() -> None:
    base = random_model(0, {"w": (6, 5), "v": (7,)})
    fts = [perturb(base, 1), perturb(base, 2)]
    SEEN.clear()
    out = merge(_spec(host_sum, cpu_only=True), base, fts, weights=[1.0, 0.5]).to_dict()
    for k in base:
        expected = base[k] + (fts[0][k] - base[k]) + (fts[1][k] - base[k]) * 0.5
        assert torch.allclose(out[k], expected, atol=1e-6, rtol=0)
    assert SEEN and all(device == "cpu" for device, _ in SEEN)


@pytest.mark.usefixtures("off_the_cpu")
def test_off_the_cpu_the_declared_method_goes_through_the_host_path() -> None:
    base = random_model(0, {"w": (6, 5)})
    result = merge(_spec(host_sum, cpu_only=True), base, [perturb(base, 1), perturb(base, 2)])
    merger = engine.TensorMerger(result.plan, result.statistics())
    merger.merge("w")
    assert merger.host_combined == {"plugin_sum"}
    undeclared = merge(_spec(host_sum, cpu_only=False), base, [perturb(base, 1), perturb(base, 2)])
    other = engine.TensorMerger(undeclared.plan, undeclared.statistics())
    other.merge("w")
    assert other.host_combined == set()


@pytest.mark.usefixtures("off_the_cpu")
def test_an_undeclared_method_failing_on_a_device_is_not_silently_moved() -> None:
    base = random_model(0, {"w": (6, 5)})
    with pytest.raises(RuntimeError, match="same device"):
        merge(_spec(refuses, cpu_only=False), base, [perturb(base, 1), perturb(base, 2)]).to_dict()


def test_builtin_methods_compute_on_the_device_of_their_inputs() -> None:
    from mergekit_dpt.merge import get_method, method_names

    assert not any(get_method(name).cpu_only for name in method_names())
