"""``sharded_topk``: the exact top-k of tensors split across processes equals ``select_topk`` on the
whole tensors, for any number of processes (simulated here by threads sharing a summing collective)."""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import pytest
import torch

from mergekit_dpt.select import Collective, FreshRequest, ShardedTopK, TieRule, select_topk, sharded_batch, sharded_topk


class ThreadWorld:
    """``world`` threads that all-reduce / all-gather through shared slots and a barrier."""

    def __init__(self, world: int) -> None:
        self.world = world
        self.barrier = threading.Barrier(world)
        self.slots: list[torch.Tensor | None] = [None] * world
        self.calls = [0] * world

    def comm(self, rank: int) -> Collective:
        def exchange(t: torch.Tensor) -> list[torch.Tensor]:
            self.calls[rank] += 1
            self.slots[rank] = t.clone()
            self.barrier.wait()
            got = [s for s in self.slots if s is not None]
            self.barrier.wait()
            return got

        def all_reduce(t: torch.Tensor) -> None:
            t.copy_(torch.stack(exchange(t)).sum(0))

        def all_gather(t: torch.Tensor) -> torch.Tensor:
            return torch.stack(exchange(t))

        return Collective(all_reduce, all_gather, rank)

    def run(self, fn: Callable[[int, Collective], Any]) -> list[Any]:
        out: list[Any] = [None] * self.world
        errors: list[BaseException] = []

        def work(rank: int) -> None:
            try:
                out[rank] = fn(rank, self.comm(rank))
            except BaseException as exc:  # surfaced below
                errors.append(exc)
                self.barrier.abort()

        threads = [threading.Thread(target=work, args=(r,)) for r in range(self.world)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        if errors:
            raise errors[0]
        return [o for o in out if o is not None]


def _shard(t: torch.Tensor, rank: int, world: int) -> tuple[torch.Tensor, int]:
    """FSDP2's dim-0 chunk of ``t`` held by ``rank`` (flat), and its flat start."""
    chunk = -(-t.shape[0] // world)
    first = min(rank * chunk, t.shape[0])
    rows = t[first : first + chunk]
    return rows.reshape(-1), first * (t[0].numel() if t.dim() > 1 else 1)


def _tensors() -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(0)
    out = {
        "a": torch.randn(7, 3, generator=gen),
        "b": torch.randn(5, generator=gen).round(),  # many ties (0, 1, 2 in magnitude)
        "c": torch.randn(3, 4, generator=gen),  # 3 rows: empty shards for world > 3
    }
    out["a"][2] = 1.0  # ties across tensors and across shards
    out["c"][0, :2] = -1.0
    return out


@pytest.mark.parametrize("world", [1, 2, 3, 5])
@pytest.mark.parametrize("count", [1, 4, 9, 20, 36])
def test_equals_select_topk_on_the_whole_tensors(world: int, count: int) -> None:
    tensors = _tensors()
    eligible = {n: torch.rand(t.shape, generator=torch.Generator().manual_seed(1)) > 0.2 for n, t in tensors.items()}
    names = list(tensors)
    expected = select_topk(tensors, count=count, rule=TieRule.EXACT_COUNT, eligible=eligible)
    want = {n: torch.nonzero(expected.mask(n, t, eligible[n]).reshape(-1)).reshape(-1) for n, t in tensors.items()}

    def fn(rank: int, comm: Collective) -> ShardedTopK:
        local = {n: _shard(t, rank, world)[0] for n, t in tensors.items()}
        elig = {n: _shard(m, rank, world)[0] for n, m in eligible.items()}
        return sharded_topk(local, names, count, comm, elig)

    answers = ThreadWorld(world).run(fn)
    for name in names:  # local indices shifted to global flat positions, ranks in order
        got = [ans.index[name] + _shard(tensors[name], r, world)[1] for r, ans in enumerate(answers)
               if name in ans.index]
        joined = torch.cat(got) if got else torch.empty(0, dtype=torch.int64)
        assert torch.equal(joined, want[name]), (world, count, name)
    assert {a.count for a in answers} == {sum(w.numel() for w in want.values())}  # at most the eligible
    assert {a.threshold for a in answers} == {expected.threshold}


def test_only_histograms_and_counts_are_exchanged() -> None:
    """float32: the scope size (summed twice: for k's rank, and inside find_ranks), two histogram
    passes and one gather of tie counts: five small collectives a call, whatever the tensors' size."""
    tensors = _tensors()
    threads = ThreadWorld(2)
    threads.run(lambda r, comm: sharded_topk({n: _shard(t, r, 2)[0] for n, t in tensors.items()}, list(tensors),
                                             5, comm))
    assert threads.calls == [5, 5]


def test_zero_count_selects_nothing() -> None:
    answers = ThreadWorld(2).run(lambda r, comm: sharded_topk({"a": torch.ones(3)}, ["a"], 0, comm))
    assert all(a.index == {} and a.count == 0 for a in answers)


@pytest.mark.parametrize("world", [1, 2, 3, 5])
@pytest.mark.parametrize("hint", [0.05, 0.6, 1.0, 1.3, 50.0])  # below, at a tie value, above the cut, too high
@pytest.mark.parametrize("count", [1, 9, 36])
def test_hinted_gather_equals_select_topk(world: int, hint: float, count: int) -> None:
    """Whatever the hint (too low, at a tied magnitude, too high), the answer is the exact one; a hint
    at or below the cut is answered by the gather, and the next hint is the same on every process."""
    tensors = _tensors()
    eligible = {n: torch.rand(t.shape, generator=torch.Generator().manual_seed(2)) > 0.3 for n, t in tensors.items()}
    names = list(tensors)
    expected = select_topk(tensors, count=count, rule=TieRule.EXACT_COUNT, eligible=eligible)
    want = {n: torch.nonzero(expected.mask(n, t, eligible[n]).reshape(-1)).reshape(-1) for n, t in tensors.items()}
    limit = 30  # small: a low hint gathers too many and falls back to the histogram passes

    def fn(rank: int, comm: Collective) -> ShardedTopK:
        local = {n: _shard(t, rank, world)[0] for n, t in tensors.items()}
        elig = {n: _shard(m, rank, world)[0] for n, m in eligible.items()}
        return sharded_topk(local, names, count, comm, elig, hint=hint, limit=limit)

    answers = ThreadWorld(world).run(fn)
    for name in names:
        got = [ans.index[name] + _shard(tensors[name], r, world)[1] for r, ans in enumerate(answers)
               if name in ans.index]
        joined = torch.cat(got) if got else torch.empty(0, dtype=torch.int64)
        assert torch.equal(joined, want[name]), (world, hint, count, name)
    assert {a.threshold for a in answers} == {expected.threshold}
    assert len({a.next_hint for a in answers}) == 1 and len({a.gathered for a in answers}) == 1
    size = sum(int(m.sum()) for m in eligible.values())
    at_or_above = sum(int(((t.abs() >= hint) & eligible[n]).sum()) for n, t in tensors.items())
    assert answers[0].gathered == (count <= at_or_above <= limit and count <= size), (hint, at_or_above)


def test_hinted_gather_exchanges_two_small_collectives() -> None:
    """A hit: one all-gather of per-tensor candidate counts, one of the candidates' keys."""
    tensors = _tensors()
    threads = ThreadWorld(2)
    answers = threads.run(lambda r, comm: sharded_topk({n: _shard(t, r, 2)[0] for n, t in tensors.items()},
                                                       list(tensors), 5, comm, hint=1.0))
    assert all(a.gathered for a in answers) and threads.calls == [2, 2]


def _in_turn(rank: int, world: int, comm: Collective, hints: tuple[float, ...], limit: int,
             batched: bool) -> tuple[list[ShardedTopK], int]:
    """Fresh requests over the same tensors, each from the pool the earlier ones left: first as one
    :func:`sharded_batch` (when ``batched``), the rest one by one; (answers, how many the batch gave)."""
    tensors, names = _tensors(), ["a", "b", "c"]
    local = {n: _shard(t, rank, world)[0] for n, t in tensors.items()}
    free = {n: _shard(m, rank, world)[0].clone() for n, m in _free(tensors).items()}
    answers: list[ShardedTopK] = []
    if batched:
        answers = sharded_batch([FreshRequest(local, c, dict(free), h, limit) for c, h in zip(COUNTS, hints)],
                                names, comm)
    done = len(answers)
    for ans in answers:
        for name, flat in ans.index.items():
            free[name][flat] = False
    for count, hint in list(zip(COUNTS, hints))[done:]:
        answers.append(sharded_topk(local, names, count, comm, free, hint=hint, limit=limit))
        for name, flat in answers[-1].index.items():
            free[name][flat] = False
    return answers, done


COUNTS = (9, 5, 7)


def _free(tensors: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {n: torch.rand(t.shape, generator=torch.Generator().manual_seed(3)) > 0.2 for n, t in tensors.items()}


@pytest.mark.parametrize("world", [1, 2, 3, 5])
@pytest.mark.parametrize(("hints", "limit", "batched"), [
    ((0.6, 0.6, 0.05), 24, 3),
    ((0.6, 0.05, 0.3), 20, 1),  # the second's pool before the batch holds 24 >= 0.05, over the limit
    ((0.6, 1.0, 0.3), 24, 1),  # what the first took leaves the second 3 >= 1.0: too few
    ((0.0, 0.6, 0.6), 24, 0),  # no hint yet
])
def test_a_batch_of_fresh_requests_answers_as_in_turn(world: int, hints: tuple, limit: int, batched: int) -> None:
    """Three requests of one step want the same coordinates (the same values, ties across tensors and
    shards): each must skip what the earlier ones took. The batch settles the requests up to the first
    with no hint, too many candidates in its pool as it was before the batch or too few left after the
    earlier ones; every answer (indices, threshold, next hint) is that of the requests made one by one,
    and the exact one."""
    got = ThreadWorld(world).run(lambda r, comm: _in_turn(r, world, comm, hints, limit, True))
    want = ThreadWorld(world).run(lambda r, comm: _in_turn(r, world, comm, hints, limit, False))
    tensors = _tensors()
    free = _free(tensors)
    assert {done for _, done in got} == {batched}
    for j, count in enumerate(COUNTS):
        expected = select_topk(tensors, count=count, rule=TieRule.EXACT_COUNT, eligible=free)
        for name, t in tensors.items():
            mask = expected.mask(name, t, free[name])
            joined = [a[j].index[name] + _shard(t, r, world)[1] for r, (a, _) in enumerate(got) if name in a[j].index]
            flat = torch.cat(joined) if joined else torch.empty(0, dtype=torch.int64)
            assert torch.equal(flat, torch.nonzero(mask.reshape(-1)).reshape(-1)), (j, name)
            free[name] = free[name] & ~mask
        for (ans, _), (ref, _) in zip(got, want):
            assert ans[j].index.keys() == ref[j].index.keys()
            assert all(torch.equal(ans[j].index[n], ref[j].index[n]) for n in ref[j].index)
            assert (ans[j].threshold, ans[j].next_hint) == (ref[j].threshold, ref[j].next_hint), j


def test_a_batch_of_fresh_requests_exchanges_two_small_collectives() -> None:
    threads = ThreadWorld(2)
    answers = threads.run(lambda r, comm: _in_turn(r, 2, comm, (0.6, 0.6, 0.05), 24, True))
    assert all(done == 3 for _, done in answers) and threads.calls == [2, 2]
