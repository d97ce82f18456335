"""What a tensor is, read from headers only: :class:`TensorInfo` and the supported dtypes.

The dtype table is the safetensors one (``"F32"`` <-> ``torch.float32`` ...). Every checkpoint format
the toolkit reads is checked against it, so a tensor that opens can always be written back.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from mergekit_dpt.errors import ParameterError


def _dtype_table() -> dict[str, torch.dtype]:
    table: dict[str, torch.dtype] = {
        "F64": torch.float64,
        "F32": torch.float32,
        "F16": torch.float16,
        "BF16": torch.bfloat16,
        "I64": torch.int64,
        "I32": torch.int32,
        "I16": torch.int16,
        "I8": torch.int8,
        "U8": torch.uint8,
        "BOOL": torch.bool,
    }
    for code, attr in (("F8_E4M3", "float8_e4m3fn"), ("F8_E5M2", "float8_e5m2")):
        dtype = getattr(torch, attr, None)  # present since torch 2.1; guard older builds
        if isinstance(dtype, torch.dtype):
            table[code] = dtype
    return table


SAFETENSORS_DTYPES: Mapping[str, torch.dtype] = _dtype_table()
"""safetensors dtype code -> torch dtype, for every dtype the toolkit reads and writes."""

DTYPE_CODES: Mapping[torch.dtype, str] = {dtype: code for code, dtype in SAFETENSORS_DTYPES.items()}
"""torch dtype -> safetensors dtype code (the inverse of :data:`SAFETENSORS_DTYPES`)."""


_INT = frozenset((int,))


def supported_dtypes() -> str:
    """The supported dtype codes, for error messages."""
    return ", ".join(SAFETENSORS_DTYPES)


@dataclass(frozen=True, slots=True)
class TensorInfo:
    """Name, shape and dtype of one tensor; ``numel`` and ``nbytes`` are derived from them.

    Build one with ``TensorInfo(name, shape, dtype)`` or :meth:`TensorInfo.of` (from a tensor). The
    shape is normalised to a tuple of ints (a ``torch.Size`` is accepted; a tuple of ints is kept as
    given, so equal shapes may share one tuple); a negative dimension or an unsupported dtype raises
    :class:`~mergekit_dpt.errors.ParameterError`. Slotted: a header may hold a million of these.
    """

    name: str
    shape: tuple[int, ...]
    dtype: torch.dtype
    numel: int = field(init=False)
    nbytes: int = field(init=False)

    def __post_init__(self) -> None:
        shape = self.shape
        if type(shape) is not tuple or not set(map(type, shape)) <= _INT:  # C-level check of the common case
            shape = tuple(map(int, shape))
            object.__setattr__(self, "shape", shape)
        if shape and min(shape) < 0:
            raise ParameterError(f"tensor {self.name!r}: negative dimension in shape {shape}")
        if self.dtype not in DTYPE_CODES:
            raise ParameterError(
                f"tensor {self.name!r}: dtype {self.dtype} is not supported (supported: {supported_dtypes()})"
            )
        numel = math.prod(shape)
        object.__setattr__(self, "numel", numel)
        object.__setattr__(self, "nbytes", numel * self.dtype.itemsize)

    @classmethod
    def of(cls, name: str, tensor: torch.Tensor) -> TensorInfo:
        """The info of an in-memory tensor (no data is touched)."""
        return cls(name, tuple(tensor.shape), tensor.dtype)

    @property
    def code(self) -> str:
        """The safetensors dtype code (``"F32"``, ``"BF16"``, ...)."""
        return DTYPE_CODES[self.dtype]
