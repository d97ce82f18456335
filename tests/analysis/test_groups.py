from __future__ import annotations

import pytest

from mergekit_dpt.errors import ParameterError
from mergekit_dpt.groups import GroupRules, assign_groups, auto_group


@pytest.mark.parametrize(
    ("name", "group"),
    [
        ("model.layers.3.self_attn.q_proj.weight", "model.layers.3"),
        ("transformer.h.11.mlp.c_fc.weight", "transformer.h.11"),
        ("blocks.0.attn.qkv.weight", "blocks.0"),
        ("encoder.layer.7.attention.self.query.weight", "encoder.layer.7"),
        ("local_former.layers.5.linear1.weight", "local_former.layers.5"),
        ("global_former.layers.2.norm1.bias", "global_former.layers.2"),
        ("model.layers.3.mlp.experts.7.w1", "model.layers.3"),
        ("model.embed_tokens.weight", "embeddings"),
        ("transformer.wte.weight", "embeddings"),
        ("lm_head.weight", "head"),
        ("model.norm.weight", "norm"),
        ("transformer.ln_f.bias", "norm"),
        ("plan_decoder.proj.weight", "plan_decoder"),
        ("bias", "bias"),
    ],
)
def test_auto_group(name: str, group: str) -> None:
    assert auto_group(name) == group


def test_user_rules_first_match_wins_and_other() -> None:
    rules = GroupRules.from_strings(["attn=\\.attn\\.", "early=layers\\.[01]\\.", "late=layers\\."])
    names = ["layers.0.attn.w", "layers.0.mlp.w", "layers.5.mlp.w", "embed.w"]
    mapping, order = assign_groups(names, rules)
    assert mapping == {"layers.0.attn.w": "attn", "layers.0.mlp.w": "early", "layers.5.mlp.w": "late",
                       "embed.w": "other"}
    assert order == ["attn", "early", "late", "other"]


def test_auto_order_is_natural() -> None:
    names = [f"layers.{i}.w" for i in (10, 2, 1)] + ["embed.weight"]
    _, order = assign_groups(names, None)
    assert order == ["embeddings", "layers.1", "layers.2", "layers.10"]


def test_metadata_rules_round_trip() -> None:
    rules = GroupRules.from_strings(["L0=^local\\.0\\."])
    assert GroupRules.from_metadata(rules.to_metadata()).group_of("local.0.w") == "L0"


@pytest.mark.parametrize("spec", ["no-equals", "=regex", "bad=("])
def test_bad_rules(spec: str) -> None:
    with pytest.raises(ParameterError):
        GroupRules.from_strings([spec])
