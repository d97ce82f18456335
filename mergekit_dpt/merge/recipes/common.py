"""What every recipe reader shares: :class:`Recipe`, key checking, and YAML loading."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from mergekit_dpt.errors import ParameterError, format_names


@dataclass(frozen=True)
class Recipe:
    """A parsed recipe: what ``dptmerge merge`` and :func:`mergekit_dpt.merge.merge` need."""

    method: str
    base: str | None
    inputs: list[str]
    params: dict[str, Any] = field(default_factory=dict)
    weights: list[float] | None = None
    names: list[str] | None = None
    masks: dict[str, str] = field(default_factory=dict)
    options: dict[str, Any] = field(default_factory=dict)
    source: str = "toml"  # "toml" | "mergekit"
    config: Any = None  # a mergekit config (recipes.mergekit_config.MergekitConfig); run it with write_recipe
    adapters: dict[str, str] = field(default_factory=dict)  # TOML: "base" or input index -> LoRA merged into it
    text_sha256: str | None = None  # sha256 of the recipe file's text (provenance)
    document: Any = None  # the recipe as written (the parsed TOML/YAML document), for provenance


def unknown_keys(keys: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
    extra = sorted(k for k in keys if k not in allowed)
    if extra:
        raise ParameterError(f"{where}: unsupported key(s) {format_names(extra)}; supported: {', '.join(allowed)}")



def load_yaml(text: str, label: str) -> Any:
    try:
        import yaml
    except ImportError:
        raise ParameterError("reading mergekit YAML recipes needs PyYAML: pip install 'mergekit-dpt[yaml]' "
                             "(or pip install pyyaml)") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ParameterError(f"{label} is not valid YAML: {exc}") from exc


