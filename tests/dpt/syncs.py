"""Count the operations that make the host wait for a device (a "sync"), on any device, CPU included.

On cuda these block until the stream has caught up: reading a value (``item``, ``tolist``, ``int``,
``float``, ``bool``), copying to the host, and every operation whose output size depends on the data
(``nonzero``, boolean indexing, ``masked_select``, ``unique``, ``bincount``). Counting them under a
``TorchFunctionMode`` on the CPU tells how many a code path would make on a GPU.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch
from torch.overrides import TorchFunctionMode

from mergekit_dpt.dpt.topk import Allocation, Allocator, Pool, Request

READS = {"item", "tolist", "__int__", "__float__", "__bool__", "__index__", "numpy", "cpu"}
DATA_SIZED = {"nonzero", "masked_select", "unique", "bincount", "repeat_interleave"}


class HostSyncs(TorchFunctionMode):
    """``with HostSyncs() as s: ...``; then ``s.count`` and ``s.calls`` (a Counter by name)."""

    def __init__(self) -> None:
        super().__init__()
        self.calls: Counter[str] = Counter()

    @property
    def count(self) -> int:
        return sum(self.calls.values())

    def __torch_function__(self, func: Any, types: Any, args: Any = (), kwargs: Any = None) -> Any:
        name = getattr(func, "__name__", "")
        if name in READS or name in DATA_SIZED or (name in ("__getitem__", "__setitem__") and _bool_index(args)):
            self.calls[name] += 1
        elif name == "to" and any(str(a) == "cpu" for a in (*args[1:], *(kwargs or {}).values())):
            self.calls["to(cpu)"] += 1
        return func(*args, **(kwargs or {}))


def _bool_index(args: Any) -> bool:
    index = args[1] if len(args) > 1 else None
    items = index if isinstance(index, tuple) else (index,)
    return any(isinstance(i, torch.Tensor) and i.dtype == torch.bool for i in items)


class CountingAllocator:
    """The trainer's allocator, counting in ``syncs`` the host syncs of every call made to it (a step's
    selection), less the calls named in ``ignore`` (on the CPU device, ``to(cpu)`` is what a
    host-to-device copy is on cuda: no wait)."""

    def __init__(self, inner: Allocator, ignore: tuple[str, ...] = ()) -> None:
        self.inner, self.ignore, self.syncs = inner, ignore, 0

    @property
    def hints(self) -> dict[str, float]:
        return self.inner.hints

    @hints.setter
    def hints(self, value: dict[str, float]) -> None:
        self.inner.hints = value

    def select(self, grads: Mapping[str, torch.Tensor | None], count: int, pool: Pool, stream: str) -> Allocation:
        with HostSyncs() as syncs:
            out = self.inner.select(grads, count, pool, stream)
        self._add(syncs)
        return out

    def select_all(self, requests: Sequence[Request], apply: Callable[[Request, Allocation], None]) -> None:
        with HostSyncs() as syncs:
            self.inner.select_all(requests, apply)
        self._add(syncs)

    def _add(self, syncs: HostSyncs) -> None:
        self.syncs += syncs.count - sum(syncs.calls[name] for name in self.ignore)
