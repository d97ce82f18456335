"""Checkpoint I/O: lazy reading of every supported format; streaming, atomic, sharded safetensors writing.

Reading::

    with open_checkpoint("model.safetensors") as ckpt:   # or a .pt/.bin/.ckpt file, or an HF folder
        for name in ckpt.keys():
            tensor = ckpt.get_tensor(name)

Writing::

    save_file({"w": w}, "out.safetensors", metadata)     # in-memory dict
    with CheckpointWriter("out/", specs, metadata, max_shard_size=parse_size("2GB")) as writer:
        writer.write(name, tensor)                        # streaming, one tensor at a time

The interface is specified in ``docs/dev/CONTRACTS.md`` (section ``mergekit_dpt.io``).
"""

from __future__ import annotations

from mergekit_dpt.io.info import DTYPE_CODES, SAFETENSORS_DTYPES, TensorInfo
from mergekit_dpt.io.locate import side_files
from mergekit_dpt.io.reader import Checkpoint, open_checkpoint
from mergekit_dpt.io.sizes import format_size, parse_size
from mergekit_dpt.io.writer import CheckpointWriter, save_file

__all__ = [
    "DTYPE_CODES",
    "SAFETENSORS_DTYPES",
    "Checkpoint",
    "CheckpointWriter",
    "TensorInfo",
    "format_size",
    "open_checkpoint",
    "parse_size",
    "save_file",
    "side_files",
]
