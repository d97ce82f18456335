"""Planning a safetensors output before any byte is written: shards, file names, offsets, header room.

All pure functions over :class:`TensorInfo` lists, so the layout is decided (and testable) up front.
"""

from __future__ import annotations

from collections.abc import Sequence

from mergekit_dpt.io.info import TensorInfo
from mergekit_dpt.io.safetensors_format import Entry

HEADER_SLACK = 8192  # spare header bytes reserved for metadata added after the plan (provenance)


def assign_shards(specs: Sequence[TensorInfo], max_shard_size: int | None) -> list[list[TensorInfo]]:
    """Greedy in name order, like Hugging Face: start a new shard when the next tensor would push the
    current one past ``max_shard_size`` bytes; a tensor larger than the limit gets a shard of its own.
    """
    shards: list[list[TensorInfo]] = [[]]
    size = 0
    for info in sorted(specs, key=lambda i: i.name):
        if max_shard_size is not None and shards[-1] and size + info.nbytes > max_shard_size:
            shards.append([])
            size = 0
        shards[-1].append(info)
        size += info.nbytes
    return shards


def shard_names(count: int) -> list[str]:
    """``model.safetensors`` for one shard, else ``model-00001-of-0000N.safetensors`` ..."""
    if count == 1:
        return ["model.safetensors"]
    return [f"model-{i:05d}-of-{count:05d}.safetensors" for i in range(1, count + 1)]


def data_layout(infos: Sequence[TensorInfo]) -> dict[str, Entry]:
    """Byte ranges in the data section, packed without holes.

    Ordered by element size (largest first), then name - the order of the reference safetensors
    writer - so every tensor starts at a multiple of its element size (the data section itself
    starts 8-byte aligned) and mmap-based readers can use it in place.
    """
    entries: dict[str, Entry] = {}
    position = 0
    for info in sorted(infos, key=lambda i: (-i.dtype.itemsize, i.name)):
        entries[info.name] = Entry(info, position, position + info.nbytes)
        position += info.nbytes
    return entries


def reserve_size(json_length: int, slack: int = HEADER_SLACK) -> int:
    """Header bytes to reserve for a JSON of ``json_length``: generous slack, a multiple of 8."""
    wanted = json_length + slack + json_length // 8
    return (wanted + 7) // 8 * 8
