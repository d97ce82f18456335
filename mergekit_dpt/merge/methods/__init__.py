"""The built-in merge methods, one module per family (registered by :func:`builtin_methods`)."""

from __future__ import annotations

from mergekit_dpt.merge.spec import MethodSpec


def builtin_methods() -> tuple[MethodSpec, ...]:
    """Every built-in method spec, in display order."""
    from mergekit_dpt.merge.methods import (
        breadcrumbs,
        consensus,
        dare,
        della,
        linear,
        model_stock,
        multislerp,
        nuslerp,
        passthrough,
        slerp,
        sparse,
        ties,
        tswitch,
    )

    return (*linear.SPECS, *ties.SPECS, *dare.SPECS, *sparse.SPECS, *tswitch.SPECS, *breadcrumbs.SPECS,
            *della.SPECS, *consensus.SPECS, *slerp.SPECS, *nuslerp.SPECS,
            *multislerp.SPECS, *model_stock.SPECS, *passthrough.SPECS)


__all__ = ["builtin_methods"]
