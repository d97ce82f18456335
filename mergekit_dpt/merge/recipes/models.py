"""Model references of a recipe: a checkpoint, or ``MODEL+LORA`` (a PEFT LoRA adapter applied to MODEL).

mergekit reads ``model: PATH+LORA_PATH`` as the model PATH with the adapter merged in
(``PeftModel.from_pretrained(PATH, LORA).merge_and_unload()``, saved in PATH's dtype): the adapter
applies to the model named before the ``+``, whatever the merge's ``base_model`` is, and the result
is then an ordinary model of the merge. :func:`open_model` opens that model lazily through the
checkpoint protocol (``mergekit_dpt.taskvector.adapted.AdaptedStore``): W = PATH's tensor + the
adapter's delta, summed in float32 and rounded once to PATH's dtype, one tensor at a time. So every
method sees weights (slerp, passthrough, model_stock) and every task-vector method sees W - base.
"""

from __future__ import annotations

from typing import Any

from mergekit_dpt.errors import ParameterError


def split_reference(ref: str, where: str) -> tuple[str, str | None]:
    """``(model path, adapter path or None)`` of ``MODEL`` or ``MODEL+LORA`` (ParameterError otherwise)."""
    parts = ref.split("+")
    if len(parts) > 2 or any(not p.strip() for p in parts):
        raise ParameterError(f"{where}: {ref!r} is not MODEL or MODEL+LORA_ADAPTER (one '+' between two paths)")
    return parts[0], (parts[1] if len(parts) == 2 else None)


def model_path(ref: str) -> str:
    """The model part of a reference (where its config.json and tokenizer live)."""
    return ref.split("+", 1)[0]


def open_model(ref: str, adapter: str | None = None) -> Any:
    """An opened checkpoint for ``ref``; ``MODEL+LORA`` (or ``adapter`` given separately, as TOML recipes
    do) opens :func:`mergekit_dpt.taskvector.adapted.open_adapted`: the model with the adapter merged in."""
    from mergekit_dpt.io import open_checkpoint

    path, lora = split_reference(ref, "model") if adapter is None else (ref, adapter)
    if lora is None:
        return open_checkpoint(path)
    from mergekit_dpt.taskvector.adapted import AdaptedModel, open_adapted

    return open_adapted(AdaptedModel(path, lora))


def identity(store: Any) -> dict[str, Any]:
    """For provenance records: the path and content fingerprint of an opened model (and its adapter)."""
    from mergekit_dpt.taskvector.adapted import AdaptedStore

    found: dict[str, Any] = {"path": str(store.path), "fingerprint": store.fingerprint()}
    if isinstance(store, AdaptedStore):
        found.update(model=store.model.base, adapter=store.model.adapter)
    return found
