"""Fixtures for the I/O tests."""

from __future__ import annotations

import pytest
import torch

from mergekit_dpt.io import SAFETENSORS_DTYPES
from tests.io.iohelpers import make_tensor


@pytest.fixture
def tensors() -> dict[str, torch.Tensor]:
    """One tensor per supported dtype, plus 0-d and empty shapes."""
    result = {
        f"t.{code.lower()}": make_tensor(dtype, (3, 5), seed)
        for seed, (code, dtype) in enumerate(SAFETENSORS_DTYPES.items())
    }
    result["scalar"] = torch.tensor(2.5)
    result["empty"] = torch.empty(0, 4)
    result["empty.bf16"] = torch.empty(2, 0, dtype=torch.bfloat16)
    return result
