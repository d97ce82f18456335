"""The best rank-r approximation of one 2-D delta, split into LoRA factors B = U S^1/2, A = S^1/2 V^T.

Exact truncated SVD (``torch.linalg.svd``) when the matrix is small next to the rank or when the rank
is picked by retained energy (which needs the whole spectrum); otherwise a randomized SVD (Halko,
Martinsson & Tropp 2011) with :data:`OVERSAMPLE` extra columns and :data:`POWER_ITERATIONS` power
iterations, drawn from an explicit generator seeded by (seed, tensor name): deterministic, and on the
matrices we tested within 1% of the exact optimum (0.4% on flat noise spectra, the worst case: see
benchmarks/bench_lora.py; tests/adapters/test_write.py checks 1%).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import torch

OVERSAMPLE = 10
POWER_ITERATIONS = 4


@dataclass(frozen=True)
class Factors:
    """delta ~= b @ a with b: (out, rank), a: (rank, in); ``error``: ||delta - b a||_F / ||delta||_F."""

    b: torch.Tensor
    a: torch.Tensor
    rank: int
    error: float
    exact_svd: bool


def generator_for(seed: int, name: str) -> torch.Generator:
    """A generator seeded by (seed, tensor name): skipping or reordering tensors changes no other draw."""
    digest = hashlib.sha256(f"{seed}\0{name}".encode()).digest()
    return torch.Generator().manual_seed(int.from_bytes(digest[:8], "little") & (2**63 - 1))


def factorize(delta: torch.Tensor, rank: int, *, min_energy: float | None = None, seed: int = 0,
              name: str = "") -> Factors:
    """LoRA factors of the 2-D float ``delta`` at ``rank`` (with ``min_energy``: the smallest rank <= ``rank``
    keeping that share of sum(s_i^2))."""
    m = delta.to(torch.float32)
    small = min(m.shape)
    exact = min_energy is not None or small <= 2 * (rank + OVERSAMPLE)
    if exact:
        u, s, vh = torch.linalg.svd(m, full_matrices=False)
    else:
        u, s, vh = randomized_svd(m, rank + OVERSAMPLE, generator_for(seed, name))
    keep = min(rank, small)
    if min_energy is not None:
        keep = min(keep, energy_rank(s, min_energy))
    root = s[:keep].sqrt()
    b = (u[:, :keep] * root).contiguous()  # (out, r)
    a = (root[:, None] * vh[:keep]).contiguous()  # (r, in)
    norm = float(torch.linalg.norm(m))
    error = float(torch.linalg.norm(m - b @ a)) / norm if norm > 0 else 0.0
    return Factors(b, a, keep, error, exact)


def energy_rank(s: torch.Tensor, min_energy: float) -> int:
    """The smallest k with sum(s[:k]^2) >= min_energy * sum(s^2) (at least 1)."""
    energy = (s.to(torch.float64) ** 2).cumsum(0)
    total = float(energy[-1]) if energy.numel() else 0.0
    if total == 0.0:
        return 1
    reached = (energy >= min_energy * total).nonzero()
    return int(reached[0]) + 1 if reached.numel() else int(s.numel())


def randomized_svd(m: torch.Tensor, q: int, generator: torch.Generator) -> tuple[torch.Tensor, ...]:
    """u (rows, q), s (q,), vh (q, cols) of a rank-q randomized SVD of ``m`` (q < min(m.shape))."""
    sketch = torch.randn(m.shape[1], q, generator=generator, dtype=m.dtype)
    basis = torch.linalg.qr(m @ sketch).Q  # (rows, q): an orthonormal basis of the range of m's sketch
    for _ in range(POWER_ITERATIONS):
        basis = torch.linalg.qr(m @ torch.linalg.qr(m.T @ basis).Q).Q
    u_small, s, vh = torch.linalg.svd(basis.T @ m, full_matrices=False)  # (q, q), (q,), (q, cols)
    return basis @ u_small, s, vh
