"""The building blocks merge methods are composed of: small pure functions over tensors.

Each takes and returns plain tensors (one parameter, or any slice of one), never modifies its
arguments unless given ``out``, and is tested on its own. TIES is ``trim -> elect_sign ->
disjoint_merge``; DARE is ``random_keep -> drop_and_rescale`` before any combination;
Localize-and-Stitch is a top-K mask then ``stitch``; the DPT paper's sparse merging is a top-K mask
then ``masked_sum``; task arithmetic and its relatives are ``task_sum``.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from mergekit_dpt.merge.rowsteps import ascending_order as ascending_order
from mergekit_dpt.merge.rowsteps import della_probabilities as della_probabilities
from mergekit_dpt.merge.rowsteps import ordered_map as ordered_map
from mergekit_dpt.merge.rowsteps import rank_window as rank_window
from mergekit_dpt.merge.rowsteps import row_blocks as row_blocks

MERGE_MODES = ("mean", "sum", "max")


def weighted_sum(deltas: Sequence[torch.Tensor], weights: Sequence[float]) -> torch.Tensor:
    """sum_t w_t * delta_t."""
    total = deltas[0] * weights[0]
    for delta, w in zip(deltas[1:], weights[1:]):
        total = total.add(delta, alpha=w)
    return total


def task_sum(deltas: Sequence[torch.Tensor], weights: Sequence[float], lam: float = 1.0,
             normalize: bool = False) -> torch.Tensor:
    """lambda * sum_t w_t delta_t, divided by sum_t w_t with ``normalize`` (task arithmetic)."""
    scale = lam / sum(weights) if normalize else lam
    return weighted_sum(deltas, weights) * scale


def trim(delta: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """``delta`` where ``keep`` is True, 0 elsewhere (the TIES trim, any top-K restriction)."""
    if keep.dtype == torch.bool and keep.shape == delta.shape and _bits(delta) is not None:
        return keep_only_(delta.clone(), keep)
    return torch.where(keep, delta, torch.zeros((), dtype=delta.dtype))


_BIT_VIEWS = {torch.float32: torch.int32, torch.float64: torch.int64, torch.float16: torch.int16,
              torch.bfloat16: torch.int16}


def _bits(values: torch.Tensor) -> torch.Tensor | None:
    dtype = _BIT_VIEWS.get(values.dtype)
    return None if dtype is None else values.view(dtype)


def keep_only_(values: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """``values`` where ``keep`` is True, +0.0 elsewhere, in place: ``torch.where(keep, values, 0)``.

    An AND of the bits with 0 or all ones (bit-identical to ``where``, NaN included, and many times
    faster on CPU); ``keep`` has ``values``' shape.
    """
    bits = _bits(values)
    if bits is None or keep.dtype != torch.bool or keep.shape != values.shape:
        return values.copy_(torch.where(keep, values, torch.zeros((), dtype=values.dtype, device=values.device)))
    bits.bitwise_and_(keep.to(bits.dtype).neg_())
    return values


DRAW_CHUNK = 1 << 16  # draws taken at a time by :func:`random_drop_`


class UniformDraws:
    """The numbers ``torch.rand(numel, generator=generator, dtype=dtype)`` draws, taken in pieces.

    Torch's CPU generator fills a tensor one draw per element in order, so consecutive pieces drawn
    from one generator are the numbers of one call: the same draws without a temporary of the
    whole tensor's size.
    """

    def __init__(self, generator: torch.Generator, dtype: torch.dtype = torch.float32) -> None:
        self._generator, self._dtype = generator, dtype

    def take(self, numel: int, out: torch.Tensor | None = None) -> torch.Tensor:
        """The next ``numel`` draws (flat; into ``out``, a 1-D buffer of at least ``numel``, if given)."""
        if out is None:
            return torch.rand(numel, generator=self._generator, dtype=self._dtype)
        return out[:numel].uniform_(generator=self._generator)


def random_drop_(delta: torch.Tensor, drop_rate: float, generator: torch.Generator,
                 also: torch.Tensor | None = None) -> torch.Tensor:
    """``delta`` (contiguous) where ``torch.rand(numel, generator=generator) >= drop_rate``, +0.0
    elsewhere, in place and in pieces (no temporaries of the tensor's size). ``also``: a flat tensor
    of as many entries (any float dtype) that gets the same entries zeroed."""
    flat = delta.view(-1)
    draws = UniformDraws(generator)
    buffer = torch.empty(min(flat.numel(), DRAW_CHUNK), dtype=torch.float32)
    for start in range(0, flat.numel(), DRAW_CHUNK):
        part = flat[start : start + DRAW_CHUNK]
        keep = draws.take(part.numel(), buffer) >= drop_rate
        keep_only_(part, keep)
        if also is not None:
            keep_only_(also[start : start + DRAW_CHUNK], keep)
    return delta


def random_keep(numel: int, drop_rate: float, generator: torch.Generator) -> torch.Tensor:
    """An i.i.d. keep-mask: each entry kept with probability 1 - drop_rate (DARE)."""
    return torch.rand(numel, generator=generator) >= drop_rate


def abs_sum64(values: torch.Tensor, wide: torch.Tensor | None = None) -> float:
    """``float(values.abs().sum(dtype=torch.float64))``: the same float64 sum, with fewer temporaries.

    ``wide``: a flat float64 buffer of ``values``' size to reuse; it is left holding the float64
    magnitudes (the sum itself reads the whole tensor at once: its bits depend on that order).
    """
    flat = values.reshape(-1)
    wide = torch.empty(flat.numel(), dtype=torch.float64, device=values.device) if wide is None else wide
    for start in range(0, flat.numel(), DRAW_CHUNK):  # piece by piece: the copy and the abs in cache
        wide[start : start + DRAW_CHUNK].copy_(flat[start : start + DRAW_CHUNK]).abs_()
    return float(wide.sum())


def drop_and_rescale(delta: torch.Tensor, keep: torch.Tensor, drop_rate: float, rescale: bool = True,
                     out: torch.Tensor | None = None) -> torch.Tensor:
    """DARE: keep the entries of ``keep``, divided by 1 - p when ``rescale`` (p = 1 keeps nothing).

    ``out`` may be ``delta`` itself (the drop in place).
    """
    if out is delta:
        kept = keep_only_(delta, keep)
    elif out is None:
        kept = trim(delta, keep)
    else:
        kept = torch.where(keep, delta, torch.zeros((), dtype=delta.dtype), out=out)
    if rescale and drop_rate < 1:
        kept.div_(1.0 - drop_rate)
    return kept


def l1_rescale_factor(before: float, after: float, eps: float = 1e-7) -> float:
    """mergekit's rescale of a sparsified tensor: match the L1 norm of the dense one (1 if tiny)."""
    if before < eps or after < eps:
        return 1.0
    return before / after


def shrink(values: torch.Tensor, threshold: float, inclusive: bool = False,
           out: torch.Tensor | None = None) -> torch.Tensor:
    """``values`` where |x| > threshold (>= with ``inclusive``), 0 elsewhere: a top-K trim by value.

    One float operation (``torch.hardshrink``); ``inclusive`` uses the next float below the threshold,
    which is exact because floats are discrete. ``out`` may be ``values`` itself.
    """
    if inclusive:
        if threshold <= 0:
            return values.clone() if out is None else (out if out is values else out.copy_(values))
        threshold = float(torch.nextafter(torch.tensor(threshold, dtype=values.dtype),
                                          torch.tensor(0.0, dtype=values.dtype)))
    return torch.hardshrink(values, threshold, out=out) if out is not None else torch.hardshrink(values, threshold)


def weighted(deltas: Sequence[torch.Tensor], weights: Sequence[float]) -> list[torch.Tensor]:
    """w_t * delta_t for each task (the delta itself where w_t = 1: no copy)."""
    return [d if w == 1 else d * w for d, w in zip(deltas, weights)]


def elect_sign(weighted: Sequence[torch.Tensor], zero_sign: float = 0.0,
               out: torch.Tensor | None = None) -> torch.Tensor:
    """sign(sum_t weighted_t), the TIES 'mass' election; a zero sum takes ``zero_sign``.

    ``zero_sign`` is +1 for PEFT/mergekit (``sum >= 0``), the global majority sign for the original
    TIES, 0 to leave such entries unmerged. Float arithmetic only (bool tensors are slow on CPU).
    """
    sign = torch.empty_like(weighted[0]) if out is None else out
    if len(weighted) == 1:
        sign.copy_(weighted[0])
    else:
        torch.add(weighted[0], weighted[1], out=sign)
        for extra in weighted[2:]:
            sign.add_(extra)
    torch.sign(sign, out=sign)
    if zero_sign in (1, -1):  # sign(s + z/2) turns 0 into z and keeps +-1
        torch.sign(sign.add_(0.5 * zero_sign), out=sign)
    elif zero_sign != 0:
        sign.add_(1 - sign.abs(), alpha=float(zero_sign))  # 1 - |sign| is 1 exactly where the sum is 0
    return sign


def agrees(delta: torch.Tensor, sign: torch.Tensor) -> torch.Tensor:
    """Entries whose sign is the elected one (zeros never agree)."""
    return delta * sign > 0


def disjoint_merge(
    weighted: Sequence[torch.Tensor], weights: Sequence[float], sign: torch.Tensor, mode: str = "mean",
    out: torch.Tensor | None = None,
) -> torch.Tensor:
    """Combine the entries that agree with ``sign`` (zeros never agree).

    ``mean``: sum of agreeing weighted deltas / sum of the agreeing tasks' weights (with unit weights
    the TIES dis-mean; mergekit's ``normalize: true``; a zero divisor counts as 1); ``sum``: the
    numerator alone; ``max``: the elected sign times the largest agreeing magnitude. Uses
    relu(sign * x) * sign = x where x agrees, 0 elsewhere: float operations only.
    """
    if mode not in MERGE_MODES:
        raise ValueError(f"disjoint merge mode must be one of {MERGE_MODES}, got {mode!r}")
    total = torch.empty_like(sign) if out is None else out
    divisor = torch.empty_like(sign) if mode == "mean" else None
    agreeing = torch.empty_like(sign) if len(weighted) > 1 else total
    for i, (delta, w) in enumerate(zip(weighted, weights)):
        target = total if i == 0 else agreeing
        torch.mul(delta, sign, out=target).clamp_(min=0)  # |x| where x agrees with the sign, else 0
        if divisor is not None:
            claims = torch.sign(target, out=divisor) if i == 0 else target.sign()
            if i == 0 and w != 1:
                divisor.mul_(w)
            elif i > 0:
                divisor.add_(claims, alpha=w)
        if i > 0:
            if mode == "max":
                torch.maximum(total, agreeing, out=total)
            else:
                total.add_(agreeing)
    total.mul_(sign)
    if divisor is not None:
        if min(weights) > 0:  # the divisor is 0 or >= the smallest weight; where it is 0 so is the total
            divisor.clamp_(min=min(weights))
        else:
            divisor.add_(1 - divisor.sign().abs())  # a zero divisor becomes 1
        total.div_(divisor)
    return total


def masked_sum(deltas: Sequence[torch.Tensor], masks: Sequence[torch.Tensor], weights: Sequence[float]) -> torch.Tensor:
    """sum_t w_t * M_t * delta_t (sparse merging with overlaps summed, as in the DPT paper)."""
    return weighted_sum([trim(d, m) for d, m in zip(deltas, masks)], weights)


def stitch(deltas: Sequence[torch.Tensor], masks: Sequence[torch.Tensor], weights: Sequence[float]) -> torch.Tensor:
    """Localize-and-Stitch: sum_t (M_t / c) * w_t * delta_t with c = number of tasks claiming an entry."""
    count = torch.zeros(deltas[0].shape, dtype=deltas[0].dtype, device=deltas[0].device)
    for m in masks:
        count = count + m
    total = masked_sum(deltas, masks, weights)
    return total / torch.where(count == 0, torch.ones((), dtype=count.dtype), count)


def binarize(kept: torch.Tensor) -> tuple[torch.Tensor, float]:
    """T-Switch: sign vector B = sign(kept) and scale alpha = ||kept||_2 / ||B||_2 (0 if all zero)."""
    sign = torch.sign(kept)
    nnz = int(torch.count_nonzero(sign))
    if nnz == 0:
        return sign, 0.0
    norm = float(torch.linalg.vector_norm(kept.double()))
    return sign, norm / nnz**0.5


def tall_masks(
    deltas: Sequence[torch.Tensor], multi_task: torch.Tensor, lambdas: Sequence[float]
) -> list[torch.Tensor]:
    """TALL masks m_t = |tau_t| > lambda_t * |tau_MTL - tau_t| (strict, as the reference)."""
    return [d.abs() > lam * (multi_task - d).abs() for d, lam in zip(deltas, lambdas)]


def consensus_mask(masks: Sequence[torch.Tensor], min_count: int) -> torch.Tensor:
    """Coordinates claimed by at least ``min_count`` of the masks (Consensus Merging)."""
    count = torch.zeros(masks[0].shape, dtype=torch.int32, device=masks[0].device)
    for m in masks:
        count = count + m
    return count >= min_count
