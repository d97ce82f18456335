"""Per-row rank steps (Model Breadcrumbs' window, DELLA's MagPrune ranks) and the ordered thread map
that runs their NumPy sorts and partitions ahead on ``--threads`` workers.

Ranks are by |x| with ties in position order (a stable sort), computed from distinct int64 keys
``bits(|x|) << b | position`` so that any NumPy sort or partition gives the stable order.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, TypeVar

import torch

_In = TypeVar("_In")
_Out = TypeVar("_Out")


def ordered_map(fn: Callable[[_In], _Out], items: Sequence[_In], workers: int | None = None) -> Iterator[_Out]:
    """``fn(item)`` for each item, in order; with more than one worker (default: torch's intra-op
    thread count, ``--threads``) computed ahead on that many threads, at most two per worker in flight.

    For per-block work that releases the GIL (NumPy sorts and partitions are single-threaded): the
    caller consumes the results in order, so anything sequential it does between them (a generator's
    draws) keeps its order. ``fn`` must not modify what other items read.
    """
    count = torch.get_num_threads() if workers is None else workers
    if count <= 1 or len(items) <= 1:
        yield from (fn(item) for item in items)
        return
    with ThreadPoolExecutor(min(count, len(items)), thread_name_prefix="dptmerge-step") as pool:
        pending: deque[Future[_Out]] = deque()
        following = iter(items)
        for item in following:
            pending.append(pool.submit(fn, item))
            if len(pending) >= 2 * count:
                break
        while pending:
            result = pending.popleft().result()
            for item in following:  # at most one more
                pending.append(pool.submit(fn, item))
                break
            yield result


def rank_window(values: torch.Tensor, drop_top: int, keep: int) -> torch.Tensor:
    """Per row (last dimension): keep the entries ranked drop_top+1 .. drop_top+keep by |x|.

    Ranks are by descending magnitude, ties in position order (a stable sort), as Model
    Breadcrumbs' two top-k masks (remove the largest, then keep the largest of the rest). Computed
    without sorting: the top-m set of a row under that order is every entry above the m-th largest
    magnitude plus the first (by position) of those equal to it, as many as m allows.
    """
    magnitude = values.abs()
    n = magnitude.shape[-1]
    if keep <= 0 or drop_top >= n:
        return torch.zeros(magnitude.shape, dtype=torch.bool, device=magnitude.device)
    keys = row_keys(magnitude, descending=True)
    if keys is None or _has_nan_key(keys, n):  # not float32 on the CPU, or a NaN: the top-k / sort route
        if not bool(torch.isfinite(magnitude).all()):  # NaN has no place in a threshold: the stable sort
            return _sorted_rank_window(magnitude, drop_top, keep)
        return top_count(magnitude, drop_top + keep) & ~top_count(magnitude, drop_top)
    high_at, low_at = n - drop_top - 1, max(n - drop_top - keep, 0)  # ascending positions of ranks
    ordered = keys.copy()  # two partitions (SIMD in NumPy) put the two order statistics in place
    ordered.partition(high_at, axis=-1)
    if low_at < high_at:
        ordered[:, :high_at].partition(low_at, axis=-1)  # the high_at smallest keys hold the other one
    low = ordered[:, low_at, None]  # the key ranked drop_top + keep (descending)
    high = ordered[:, high_at, None]  # the key ranked drop_top + 1
    return torch.from_numpy((keys >= low) & (keys <= high))


def _has_nan_key(keys: Any, n: int) -> bool:
    """Whether :func:`row_keys` of rows of ``n`` hold a NaN (a magnitude above +inf)."""
    return int(keys.max()) >> max(1, (n - 1).bit_length()) > 0x7F800000


def row_keys(magnitude: torch.Tensor, descending: bool = False) -> Any:
    """Per row of a 2-D float32 CPU tensor of magnitudes, int64 keys that order (|x|, position).

    key = bits(|x|) * 2^b + position (``descending``: n - 1 - position), with b bits for a position:
    distinct keys whose ascending order is the ascending order of magnitudes with ties by position
    (``descending``: a stable descending sort read backwards). A NumPy array; None if not
    applicable (another dtype or device, or rows too long for 63 bits).
    """
    import numpy as np

    if magnitude.dtype != torch.float32 or magnitude.device.type != "cpu" or magnitude.dim() != 2:
        return None
    n = magnitude.shape[-1]
    shift = max(1, (n - 1).bit_length())
    if shift > 32:
        return None
    positions = np.arange(n - 1, -1, -1) if descending else np.arange(n)
    keys = np.left_shift(magnitude.contiguous().view(torch.int32).numpy(), shift, dtype=np.int64)
    return np.bitwise_or(keys, positions, out=keys)


def sorted_row_keys(keys: Any) -> Any:
    """:func:`row_keys` sorted along each row (a copy), or None if a row holds a NaN."""
    ordered = keys.copy()
    ordered.sort(axis=-1)  # distinct keys: any sort gives the stable order (NumPy's is SIMD)
    return None if _has_nan_key(ordered[:, -1], keys.shape[-1]) else ordered


def top_count(magnitude: torch.Tensor, m: int) -> torch.Tensor:
    """Per row: the m largest entries of ``magnitude`` (finite), ties broken by position (first kept)."""
    n = magnitude.shape[-1]
    if m <= 0 or n == 0:
        return torch.zeros(magnitude.shape, dtype=torch.bool, device=magnitude.device)
    if m >= n:
        return torch.ones(magnitude.shape, dtype=torch.bool, device=magnitude.device)
    if m <= n // 2:  # the m-th largest: the smallest of the m largest, or the largest of the n - m + 1 smallest
        cut = magnitude.topk(m, dim=-1, sorted=False).values.amin(-1, keepdim=True)
    else:
        cut = magnitude.topk(n - m + 1, dim=-1, largest=False, sorted=False).values.amax(-1, keepdim=True)
    above = magnitude > cut
    at = magnitude == cut
    quota = m - above.sum(-1, keepdim=True)
    return above | (at & (at.cumsum(-1) <= quota))


def _sorted_rank_window(magnitude: torch.Tensor, drop_top: int, keep: int) -> torch.Tensor:
    """:func:`rank_window` by a stable descending sort (the definition; also for non-finite rows)."""
    order = torch.argsort(magnitude, dim=-1, descending=True, stable=True)
    rank = torch.empty_like(order)
    positions = torch.arange(magnitude.shape[-1], device=magnitude.device).expand_as(order)
    rank.scatter_(-1, order, positions)
    return (rank >= drop_top) & (rank < drop_top + keep)


ROW_BLOCK = 1 << 18  # entries per block of rows: bounds the sort temporaries of per-row steps


def row_blocks(rows: torch.Tensor) -> list[torch.Tensor]:
    """``rows`` (2-D) in blocks of about ROW_BLOCK entries (views; per-row steps give the same result)."""
    per_block = max(1, ROW_BLOCK // max(rows.shape[-1], 1))
    return [rows[i : i + per_block] for i in range(0, rows.shape[0], per_block)]


def della_probabilities(values: torch.Tensor, density: float, epsilon: float,
                        order: torch.Tensor | None = None) -> torch.Tensor:
    """DELLA MagPrune keep-probabilities per row (last dimension).

    Ranks r = 1..n by ascending |x| (ties in position order), rho = (r - 1) / (n - 1), and
    p = density - epsilon + 2 * epsilon * rho; a row of one entry gets p = density. ``order``:
    :func:`ascending_order` of ``values``, if already computed.
    """
    n = values.shape[-1]
    if n == 1:
        return torch.full(values.shape, density, dtype=values.dtype, device=values.device)
    order = ascending_order(values) if order is None else order
    table = _della_table(torch.arange(n, device=values.device), n, density, epsilon, values.dtype)
    probs = torch.empty(values.shape, dtype=values.dtype, device=values.device)
    return probs.scatter_(-1, order, table.expand_as(probs))  # rank r gets p(r)


def ascending_order(values: torch.Tensor) -> torch.Tensor:
    """Per row (last dimension): the positions of the entries by ascending |x|, ties by position (the
    stable argsort of |x|). From one NumPy sort of :func:`row_keys` for float32 CPU rows without NaN."""
    n = values.shape[-1]
    magnitude = values.abs()
    keys = row_keys(magnitude.view(-1, n)) if n > 1 else None
    ordered = None if keys is None else sorted_row_keys(keys)
    if ordered is None:
        return torch.argsort(magnitude, dim=-1, stable=True)
    return torch.from_numpy(ordered & ((1 << max(1, (n - 1).bit_length())) - 1)).view(values.shape)


def _della_table(rank: torch.Tensor, n: int, density: float, epsilon: float, dtype: torch.dtype) -> torch.Tensor:
    rho = rank.to(dtype) / (n - 1)
    return (density - epsilon) + 2 * epsilon * rho
