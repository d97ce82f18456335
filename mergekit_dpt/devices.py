"""The ``--device`` option of ``merge`` and ``analyze``: parsing, checking, and device-side scratch buffers.

``cpu`` (the default) is today's path exactly: no tensor is copied anywhere. ``cuda`` / ``cuda:N``
move each tensor (or chunk) to that device after it is read, compute there and bring the result
back; what is bit-identical to the CPU path and what agrees within 1e-6 is listed in the README
("Merging on a GPU").
"""

from __future__ import annotations

import torch

from mergekit_dpt.buffers import Buffers
from mergekit_dpt.errors import ParameterError

CPU = torch.device("cpu")


class DeviceError(ParameterError):
    """A ``--device`` that is malformed, or names a device this machine does not have."""


def parse_device(text: str | torch.device | None, option: str = "--device") -> torch.device:
    """``cpu`` (also None), ``cuda`` or ``cuda:N`` as a checked :class:`torch.device`.

    Raises :class:`DeviceError` (CLI exit 1) naming ``option`` for anything else, and for a CUDA
    device that torch cannot use here (no CUDA build, no GPU, or N past the last GPU).
    """
    if text is None:
        return CPU
    try:
        device = torch.device(text)
    except (RuntimeError, TypeError) as exc:
        raise DeviceError(f"{option} {str(text)!r} is not a device: use cpu, cuda or cuda:N") from exc
    if device.type == "cpu":
        if device.index not in (None, 0):
            raise DeviceError(f"{option} {str(text)!r}: use cpu (there is one CPU device)")
        return CPU
    if device.type != "cuda":
        raise DeviceError(f"{option} {str(text)!r}: only cpu, cuda and cuda:N are supported")
    if not torch.cuda.is_available():
        raise DeviceError(f"{option} {str(text)!r}: CUDA is not available on this machine (torch "
                          f"{torch.__version__}, CUDA build: {torch.version.cuda or 'none'}); "
                          f"run with {option} cpu or install a CUDA build of torch on a machine with a GPU")
    count = torch.cuda.device_count()
    index = 0 if device.index is None else device.index
    if index >= count:
        raise DeviceError(f"{option} {str(text)!r}: this machine has {count} CUDA device(s) "
                          f"(cuda:0..cuda:{count - 1}); pick one of those or use {option} cpu")
    return torch.device("cuda", index)


def is_cpu(device: torch.device) -> bool:
    return device.type == "cpu"


class DeviceBuffers(Buffers):
    """:class:`Buffers` whose scratch tensors live on ``device`` (plain Buffers on the CPU)."""

    def __init__(self, device: torch.device = CPU) -> None:
        super().__init__()
        self.device = device

    def get(self, name: str, n: int, dtype: torch.dtype) -> torch.Tensor:
        if is_cpu(self.device):
            return super().get(name, n, dtype)
        buf = self._bufs.get((name, dtype))
        if buf is None or buf.numel() < n or buf.device != self.device:
            buf = torch.empty(max(n, 1), dtype=dtype, device=self.device)
            self._bufs[(name, dtype)] = buf
        return buf[:n]

    def upload(self, name: str, values: torch.Tensor) -> torch.Tensor:
        """``values`` copied into device buffer ``name`` (``values`` itself on the CPU)."""
        if is_cpu(self.device) or values.device == self.device:
            return values
        out = self.get(name, values.numel(), values.dtype).view(values.shape)
        out.copy_(values)
        return out
