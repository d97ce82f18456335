"""The checkpoints, recipes and output comparisons of ``bench_merge.py``.

Models are Llama-style (the tensor names, shapes and ``config.json`` of transformers'
``LlamaForCausalLM``, so mergekit reads them), built tensor by tensor and streamed to disk, so
building the 1.1B model needs about one tensor of memory: weights ~ N(0, 0.02) (norms 1, as
transformers initialises them), fine-tunes = base + 0.01 * std(tensor) * N(0, 1), seeded.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

SIZES: dict[str, dict[str, int]] = {
    "tiny": {"hidden": 64, "layers": 2, "intermediate": 176, "vocab": 1000, "heads": 4},  # tests of the harness
    "220m": {"hidden": 1024, "layers": 12, "intermediate": 2816, "vocab": 32000, "heads": 16},  # 219.7M parameters
    "1.1b": {"hidden": 2048, "layers": 22, "intermediate": 5632, "vocab": 32000, "heads": 32},  # 1.1B, 4.4 GB a file
}


def llama_shapes(size: dict[str, int]) -> dict[str, tuple[int, ...]]:
    """The parameter names and shapes of LlamaForCausalLM (untied head, as many kv heads as heads)."""
    h, i, v = size["hidden"], size["intermediate"], size["vocab"]
    shapes: dict[str, tuple[int, ...]] = {"lm_head.weight": (v, h), "model.embed_tokens.weight": (v, h),
                                          "model.norm.weight": (h,)}
    for layer in range(size["layers"]):
        p = f"model.layers.{layer}."
        shapes.update({p + "input_layernorm.weight": (h,), p + "post_attention_layernorm.weight": (h,),
                       p + "mlp.down_proj.weight": (h, i), p + "mlp.gate_proj.weight": (i, h),
                       p + "mlp.up_proj.weight": (i, h)})
        for proj in ("q", "k", "v", "o"):
            shapes[p + f"self_attn.{proj}_proj.weight"] = (h, h)
    return shapes


def config_json(size: dict[str, int]) -> dict[str, Any]:
    return {"architectures": ["LlamaForCausalLM"], "model_type": "llama", "hidden_size": size["hidden"],
            "intermediate_size": size["intermediate"], "num_hidden_layers": size["layers"],
            "num_attention_heads": size["heads"], "num_key_value_heads": size["heads"],
            "vocab_size": size["vocab"], "max_position_embeddings": 2048, "rms_norm_eps": 1e-6,
            "hidden_act": "silu", "tie_word_embeddings": False, "torch_dtype": "float32",
            "bos_token_id": 1, "eos_token_id": 2}


def build_models(root: Path, size: dict[str, int]) -> tuple[Path, Path, Path]:
    """base/, ft1/, ft2/ under ``root`` (reused when already complete)."""
    import torch

    from mergekit_dpt.io import CheckpointWriter, TensorInfo

    folders = root / "base", root / "ft1", root / "ft2"
    if all((f / "model.safetensors").is_file() for f in folders):
        return folders
    shapes = llama_shapes(size)
    specs = [TensorInfo(k, s, torch.float32) for k, s in shapes.items()]
    for folder in folders:
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "config.json").write_text(json.dumps(config_json(size), indent=2))
    writers = [CheckpointWriter(f / "model.safetensors", specs, {"format": "pt"}, overwrite=True) for f in folders]
    with writers[0], writers[1], writers[2]:
        for n, (key, shape) in enumerate(sorted(shapes.items())):
            gen = torch.Generator().manual_seed(n)
            base = torch.ones(shape) if len(shape) == 1 else 0.02 * torch.randn(shape, generator=gen)
            writers[0].write(key, base)
            scale = 0.01 * float(base.std().clamp(min=1e-3)) if base.numel() > 1 else 1e-5
            for seed, writer in ((1, writers[1]), (2, writers[2])):
                noise = torch.randn(shape, generator=torch.Generator().manual_seed(1000 * seed + n))
                writer.write(key, base + scale * noise)
    return folders


def write_recipes(out: Path, base: Path, ft1: Path, ft2: Path) -> dict[str, Path]:
    """mergekit YAML recipes: TIES (density 0.2), DARE-TIES (density 0.5) and task arithmetic."""
    recipes = {
        "ties": ("ties", "{weight: 1.0, density: 0.2}", "parameters:\n  normalize: true\n"),
        "dare_ties": ("dare_ties", "{weight: 1.0, density: 0.5}", "parameters:\n  normalize: true\n"),
        "task_arithmetic": ("task_arithmetic", "{weight: 1.0}", ""),
    }
    paths = {}
    for name, (method, params, extra) in recipes.items():
        path = out / f"{name}.yml"
        path.write_text(f"merge_method: {method}\nbase_model: {base}\nmodels:\n"
                        f"  - model: {ft1}\n    parameters: {params}\n"
                        f"  - model: {ft2}\n    parameters: {params}\n{extra}dtype: float32\n")
        paths[name] = path
    return paths


def compare(ours: Path, theirs: Path, ties_of: tuple[Path, list[Path], float] | None = None) -> dict[str, Any]:
    """Entry by entry: max |ours - theirs|, how many differ by more than 1e-6, and (with ``ties_of`` =
    (base, fine-tunes, percent)) how many of those are not at a per-tensor top-K threshold tie."""
    from mergekit_dpt.io import open_checkpoint

    a, b = open_checkpoint(ours), open_checkpoint(theirs)
    worst, over, unexplained, total = 0.0, 0, 0, 0
    for key in a.keys():
        x, y = a.get_tensor(key).double(), b.get_tensor(key).double()
        diff = (x - y).abs()
        worst = max(worst, float(diff.max()))
        bad = diff > 1e-6
        total += x.numel()
        if bad.any():
            over += int(bad.sum())
            if ties_of is not None:
                unexplained += int((bad & ~_at_threshold(key, *ties_of)).sum())
    out: dict[str, Any] = {"max_abs_diff": worst, "entries_over_1e-6": over, "entries": total}
    if ties_of is not None:
        out["not_at_a_threshold_tie"] = unexplained
    return out


def _at_threshold(key: str, base: Path, fts: list[Path], percent: float) -> Any:
    """Coordinates where some task's |delta| equals its per-tensor top-K threshold (tie-breaking)."""
    import torch

    from mergekit_dpt.io import open_checkpoint
    from mergekit_dpt.select import keep_count

    b = open_checkpoint(base).get_tensor(key).float()
    hit = torch.zeros(b.shape, dtype=torch.bool)
    for ft in fts:
        mag = (open_checkpoint(ft).get_tensor(key).float() - b).abs()
        k = max(1, keep_count(mag.numel(), percent))
        hit |= mag == torch.topk(mag.reshape(-1), k).values.min()
    return hit
