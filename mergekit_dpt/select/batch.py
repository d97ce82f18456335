"""The hinted gather on a device: every request of a batch placed on the device, one host sync for all.

:meth:`~mergekit_dpt.select.gather.TopKAllocator.select_all` answers a DPT step's requests (every
task's forced overlap and new coordinates, in the step's order) with the work below and one
``tolist``, whatever the number of tasks and tensors. Each request is cut as
:mod:`mergekit_dpt.select.gather` explains (``nonzero_static`` at ``min(numel, limit)`` per tensor,
``topk`` for the k-th value, ties by a cumulative count in position order, the per-tensor counts by
``searchsorted``), with no value read on the host. A later request must see what the earlier ones took
before any of it is known on the host, so the batch keeps one scratch byte per scope coordinate on the
device (its *claims*): after a fresh request its chosen coordinates are marked with the owner's id
(through their scope positions, a padding slot taking the fill entries), a later fresh request drops
every marked coordinate from its candidates, a later request from others' coordinates adds those
marked by another owner. That is exactly the pool each request would see had the earlier answers been
added to the masks first, so the candidates, the answers and the next hints are those of the requests
made one by one (``tests/dpt/test_syncs.py`` checks both). Then one transfer brings back, per request,
its candidates' total, threshold, next-hint key and per-tensor counts. The answers hold up to the first
request whose hint gathered too few or too many candidates; from there the caller asks one by one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch

from mergekit_dpt.select.request import HINT_BACKOFF, HINT_RANK, Allocation, EligiblePool, Request, float_of, key_of


class TopKAllocator(Protocol):
    """What the batch reads of :class:`mergekit_dpt.select.gather.TopKAllocator` (kept as a protocol:
    the allocator imports this module)."""

    names: list[str]
    shapes: dict[str, torch.Size]
    kdtype: torch.dtype
    hints: dict[str, float]
    gather_factor: int
    gather_min: int
    offsets: dict[str, int]

    def bounds(self, sizes: list[int], device: torch.device) -> torch.Tensor: ...

    def claims_buffer(self, n: int, device: torch.device) -> torch.Tensor: ...

    def candidates(self, name: str, grad: torch.Tensor, hint_key: int,
                   pool: EligiblePool) -> tuple[torch.Tensor, torch.Tensor]: ...


@dataclass
class Cut:
    """One request placed on the device, waiting for its host values (``stats``)."""

    count: int
    limit: int
    hint_key: int
    names: list[str]  # the tensors with a gradient, in scope order
    index: torch.Tensor  # the chosen flat indices, tensor by tensor (valid once ``stats`` says so)
    stats: torch.Tensor  # int64: candidates' total, threshold key, next-hint key, kept per tensor
    places: torch.Tensor | None = None  # the chosen coordinates' scope positions (fill: the padding slot)


class Claims:
    """The batch's scratch: per scope coordinate, the id of the owner a fresh request gave it (0: none)."""

    def __init__(self, alloc: TopKAllocator, device: torch.device) -> None:
        self.owners: dict[str, int] = {}
        self.offsets = alloc.offsets
        self.size = sum(alloc.shapes[n].numel() for n in alloc.names)
        self.ids = alloc.claims_buffer(self.size + 1, device)  # the last slot takes fill entries
        self.ids.zero_()
        self.any = False

    def id_of(self, owner: str) -> int:
        return self.owners.setdefault(owner, len(self.owners) + 1)

    def adjust(self, name: str, keys: torch.Tensor, hint_key: int, above: torch.Tensor, req: Request) -> None:
        """Candidates of ``req`` in tensor ``name`` as if the earlier answers were in the masks already."""
        if not self.any:
            return
        marked = self.ids[self.offsets[name] : self.offsets[name] + keys.numel()]
        if req.fresh:  # taken by an earlier fresh request: no longer free
            above.logical_and_(marked == 0)
        else:  # owned now by another owner: joins the pool of others' coordinates
            other = (marked != 0).logical_and_(marked != self.id_of(req.owner))
            above.logical_or_(other.logical_and_(torch.ge(keys, hint_key)))

    def take(self, cut: Cut, owner: str) -> None:
        if cut.places is not None:
            self.ids[cut.places] = self.id_of(owner)
            self.any = True


def cut(alloc: TopKAllocator, req: Request, hint_key: int, limit: int, claims: Claims | None = None) -> Cut | None:
    """``req`` answered on the device from the candidates at or above ``hint_key`` (None: no gradient)."""
    names, found, index, keys, places = [], [], [], [], []
    for name in alloc.names:
        grad = req.grads.get(name)
        if grad is None:
            continue
        flat_keys, above = alloc.candidates(name, grad, hint_key, req.pool)
        if claims is not None:
            claims.adjust(name, flat_keys, hint_key, above, req)
        where = torch.nonzero_static(above, size=min(flat_keys.numel(), limit), fill_value=-1).reshape(-1)
        names.append(name)
        found.append(torch.count_nonzero(above))
        index.append(where)
        keys.append(torch.where(where >= 0, flat_keys[where.clamp(min=0)], -1))  # padding: below any key
        if claims is not None:
            places.append(torch.where(where >= 0, where + claims.offsets[name], claims.size))
    if not names:
        return None
    pool_keys = torch.cat(keys)  # candidates in position order, each tensor's padding after them
    count, n = req.count, pool_keys.numel()
    wanted = min(max(HINT_RANK * count, count), n)
    top = torch.topk(pool_keys, wanted).values  # descending
    threshold = top[min(count, wanted) - 1]
    above, ties = pool_keys > threshold, pool_keys == threshold
    keep = above | (ties & (torch.cumsum(ties, 0) <= count - above.sum()))  # exactly count, ties by position
    positions = torch.nonzero_static(keep, size=count, fill_value=n).reshape(-1)
    kept = torch.diff(torch.searchsorted(positions, alloc.bounds([k.numel() for k in keys], positions.device)))
    total = torch.stack(found).sum()
    stats = torch.cat([total.view(1).long(), threshold.view(1).long(), top[-1].view(1).long(), kept])
    chosen = Cut(count, limit, hint_key, names, torch.cat(index)[positions.clamp(max=n - 1)], stats)
    if claims is not None:
        chosen.places = torch.cat([*places, pool_keys.new_full((1,), claims.size, dtype=torch.int64)])[positions]
    return chosen


def settle(c: Cut, host: Sequence[int], kdtype: torch.dtype) -> tuple[Allocation, float] | int:
    """The answer and the next hint from the host values of ``c``, or its candidates' total when
    that is not in ``[count, limit]`` (the answer does not hold then)."""
    total = int(host[0])
    if not c.count <= total <= c.limit:
        return total
    chosen: dict[str, torch.Tensor] = {}
    start = 0
    for name, n_kept in zip(c.names, host[3:]):
        if n_kept:
            chosen[name] = c.index[start : start + n_kept]
        start += n_kept
    if total >= HINT_RANK * c.count:
        next_hint = float_of(int(host[2]), kdtype)
    else:
        next_hint = float_of(c.hint_key, kdtype) * HINT_BACKOFF
    return Allocation(chosen, c.count, float_of(int(host[1]), kdtype), True), next_hint


def answer_on_device(alloc: TopKAllocator, requests: Sequence[Request]) -> list[tuple[Allocation, float | None]]:
    """The answers (and next hints; None: unchanged) of the longest prefix of ``requests`` that the
    hinted gather settles, in one host sync (module docstring)."""
    cuts: list[Cut | None] = []  # None: nothing asked for
    claims: Claims | None = None
    live = [i for i, r in enumerate(requests) if r.count > 0]
    for i, req in enumerate(requests):
        if req.count <= 0:
            cuts.append(None)
            continue
        hint = alloc.hints.get(req.stream, 0.0)
        if not hint > 0.0:  # no hint yet (also NaN): asked one by one from here
            break
        later = req.fresh and i < live[-1]  # a later request must see what this one takes
        if claims is None and later:
            claims = Claims(alloc, _device_of(req))
        limit = max(alloc.gather_factor * req.count, alloc.gather_min)
        placed = cut(alloc, req, key_of(hint, alloc.kdtype), limit, claims)
        if placed is None:
            break
        cuts.append(placed)
        if claims is not None and later:
            claims.take(placed, req.owner)
    placed_cuts = [c for c in cuts if c is not None]
    host = torch.cat([c.stats for c in placed_cuts]).tolist() if placed_cuts else []  # the one sync
    out: list[tuple[Allocation, float | None]] = []
    start = 0
    for c in cuts:
        if c is None:
            out.append((Allocation({}, 0, 0.0, True), None))
            continue
        answer = settle(c, host[start : start + 3 + len(c.names)], alloc.kdtype)
        start += 3 + len(c.names)
        if isinstance(answer, int):
            break
        out.append(answer)
    return out


def _device_of(req: Request) -> torch.device:
    for grad in req.grads.values():
        if grad is not None:
            return grad.device
    return torch.device("cpu")
