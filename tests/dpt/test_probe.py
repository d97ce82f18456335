"""allocation="auto": shares from a gradient probe (coverage of the Fisher mass), deterministic."""

from __future__ import annotations

from fractions import Fraction

import pytest
import torch
from torch import nn

from mergekit_dpt.dpt import DPTTrainer, probe_allocation
from mergekit_dpt.dpt.probe import coverage, shares_from_coverage
from mergekit_dpt.errors import ParameterError


def test_coverage_counts_the_smallest_share_holding_the_mass() -> None:
    fisher = [torch.tensor([8.0, 1.0, 1.0, 0.0]), torch.tensor([0.0, 0.0, 0.0, 0.0, 0.0, 0.0])]
    assert coverage(fisher, 0.8) == pytest.approx(1 / 10)  # 8 of 10 in one coordinate
    assert coverage(fisher, 0.9) == pytest.approx(2 / 10)
    assert coverage(fisher, 1.0) == pytest.approx(3 / 10)


def test_shares_follow_coverage_within_bounds() -> None:
    assert shares_from_coverage({"a": 0.3, "b": 0.1}) == {"a": Fraction(3, 4), "b": Fraction(1, 4)}
    clamped = shares_from_coverage({"a": 0.99, "b": 0.001})
    assert clamped == {"a": Fraction(9, 10), "b": Fraction(1, 10)}
    assert sum(shares_from_coverage({"a": 1, "b": 2, "c": 3}, total=0.8).values()) <= Fraction(4, 5)
    with pytest.raises(ParameterError):
        shares_from_coverage({"a": 1.0}, bounds=(0.5, 0.2))


def _model_and_tasks():
    torch.manual_seed(0)
    model = nn.Sequential(nn.Linear(16, 16))
    x = torch.randn(64, 16)
    w_dense, w_sparse = torch.randn(16, 16), torch.zeros(16, 16)
    w_sparse[0, 0] = 3.0
    batches = [(x[i : i + 16], x[i : i + 16] @ w_dense.T, x[i : i + 16] @ w_sparse.T) for i in range(0, 64, 16)]

    def dense(m, b):  # a target that needs every weight
        return nn.functional.mse_loss(m(b[0]), b[1])

    def sparse(m, b):  # a target that only one weight (plus biases) explains
        return nn.functional.mse_loss(m(b[0]), b[2])

    return model, {"dense": dense, "sparse": sparse}, batches


def test_probe_gives_the_spread_task_more_and_leaves_the_model_alone() -> None:
    model, tasks, batches = _model_and_tasks()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    rng = torch.get_rng_state()
    probe = probe_allocation(model, tasks, batches, batches=4)
    assert probe.shares["dense"] > probe.shares["sparse"]
    assert probe.coverage["dense"] > probe.coverage["sparse"]
    assert all(torch.equal(before[k], v) for k, v in model.state_dict().items())
    assert torch.equal(torch.get_rng_state(), rng)
    assert all(p.grad is None for p in model.parameters())


def test_trainer_auto_allocation_is_deterministic_and_recorded() -> None:
    model, tasks, batches = _model_and_tasks()
    runs = []
    for _ in range(2):
        trainer = DPTTrainer(model, tasks, allocation="auto", lr=1e-2, progress=False, probe_batches=4)
        result = trainer.fit(batches, epochs=2)
        runs.append(result)
    a, b = runs
    probe = a.record["allocation_probe"]
    assert probe["shares"]["dense"] > probe["shares"]["sparse"]
    assert a.record["config"]["auto_allocation"] is True
    assert all(torch.equal(a.materials[t][k], b.materials[t][k]) for t in a.tasks for k in a.materials[t])
    sizes = a.record["mask_sizes"]
    assert sizes["dense"] > sizes["sparse"]
    with pytest.raises(ParameterError):
        DPTTrainer(model, tasks, allocation="automatic")


def test_auto_allocation_resumes(tmp_path) -> None:
    model, tasks, batches = _model_and_tasks()
    state = tmp_path / "state.safetensors"
    first = DPTTrainer(model, tasks, allocation="auto", lr=1e-2, progress=False, probe_batches=4)
    done = first.fit(batches, epochs=2, state_path=state, state_every=3)
    again = DPTTrainer(model, tasks, allocation="auto", lr=1e-2, progress=False, probe_batches=4)
    resumed = again.fit(batches, epochs=2, state_path=state)  # probes the same shares, then resumes
    assert all(torch.equal(done.materials[t][k], resumed.materials[t][k])
               for t in done.tasks for k in done.materials[t])


@pytest.mark.parametrize("world", [1, 2, 3])
@pytest.mark.parametrize("mass", [0.5, 0.9, 1.0])
def test_sharded_coverage_equals_coverage(world: int, mass: float) -> None:
    """FSDP: each rank holds dim-0 chunks of every Fisher tensor; all-reduced histograms give the coverage."""
    from mergekit_dpt.dpt.probe import sharded_coverage
    from tests.select.test_sharded import ThreadWorld

    gen = torch.Generator().manual_seed(0)
    fisher = [torch.rand(7, 3, generator=gen) ** 4, torch.rand(5, generator=gen).round(), torch.zeros(3)]

    def part(t: torch.Tensor, rank: int) -> torch.Tensor:
        chunk = -(-t.shape[0] // world)
        return t[rank * chunk : (rank + 1) * chunk]

    got = ThreadWorld(world).run(lambda r, comm: sharded_coverage([part(f, r) for f in fisher], mass,
                                                                  comm.all_reduce))
    assert got == [pytest.approx(coverage(fisher, mass), abs=0)] * world
