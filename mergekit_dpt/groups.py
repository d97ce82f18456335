"""Layer groups: which part of a model a parameter belongs to.

Resolution order: user rules (``--group NAME=REGEX``, first match wins, unmatched names go to
``other``), else rules stored in the checkpoint metadata under ``mergekit_dpt.groups`` (a JSON list
of ``[name, regex]`` pairs; the bundled motion model writes its L0..L5 / G0..G2 rules there), else
:func:`auto_group`.
"""

from __future__ import annotations

import json
import re
import sys
import warnings
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

from mergekit_dpt.errors import ParameterError

GROUPS_METADATA_KEY = "mergekit_dpt.groups"
OTHER = "other"

_NUMBERED = re.compile(r"^((?:[^.]+\.)*?)(\d+)(?:\.|$)")
_EMBED = re.compile(r"(^|\.)(embed\w*|wte|wpe|tok_embeddings|pos_embed\w*|position_embeddings|word_embeddings)(\.|$)")
_NORM = re.compile(r"(^|\.)(\w*norm\w*|ln_f|ln_\d*|ln)(\.|$)", re.IGNORECASE)
_HEAD = re.compile(r"(^|\.)(lm_head|head|heads|classifier|score|output)(\.|$)")
_DIGITS = re.compile(r"(\d+)")


def auto_group(name: str) -> str:
    """The automatic group of a parameter name.

    A numbered block (``model.layers.3.``, ``transformer.h.3.``, ``blocks.3.``, ``encoder.layer.3.``,
    ``local_former.layers.3.``) gives one group per index and block family: the name up to and
    including the first numeric component. Other names: ``embeddings``, ``norm`` or ``head`` when
    they look like one, else their top-level module.
    """
    match = _NUMBERED.match(name)
    if match:
        return f"{match.group(1)}{match.group(2)}"
    if _EMBED.search(name):
        return "embeddings"
    if _HEAD.search(name):
        return "head"
    if _NORM.search(name):
        return "norm"
    return name.split(".", 1)[0] if "." in name else name


@dataclass(frozen=True)
class GroupRules:
    """Ordered ``(name, compiled regex)`` rules; the first ``re.search`` match wins."""

    rules: tuple[tuple[str, re.Pattern[str]], ...]

    @classmethod
    def from_pairs(cls, pairs: Iterable[Sequence[str]], source: str = "--group") -> GroupRules:
        compiled = []
        for pair in pairs:
            if not isinstance(pair, (list, tuple)) or len(pair) != 2 or not all(isinstance(p, str) for p in pair) \
                    or not pair[0]:
                raise ParameterError(f"{source}: a group rule is NAME=REGEX (a name and a regex), got {pair!r}")
            name, pattern = pair[0], pair[1]
            try:
                compiled.append((name, re.compile(pattern)))
            except re.error as exc:
                raise ParameterError(f"{source}: group {name!r} has an invalid regex {pattern!r}: {exc}") from None
        return cls(tuple(compiled))

    @classmethod
    def from_strings(cls, specs: Iterable[str]) -> GroupRules:
        """Rules from ``NAME=REGEX`` strings (the CLI form)."""
        pairs = []
        for spec in specs:
            name, sep, pattern = spec.partition("=")
            if not sep or not name.strip():
                raise ParameterError(f"--group {spec!r}: expected NAME=REGEX, e.g. --group 'attn=\\.attn\\.'")
            pairs.append((name.strip(), pattern))
        return cls.from_pairs(pairs)

    @classmethod
    def from_metadata(cls, metadata: Mapping[str, str]) -> GroupRules | None:
        raw = metadata.get(GROUPS_METADATA_KEY)
        if raw is None:
            return None
        try:
            pairs = json.loads(raw)
        except (json.JSONDecodeError, RecursionError):  # a hostile file's metadata: fall back to auto groups
            return None
        if not isinstance(pairs, list):
            return None
        risky = [p[1] for p in pairs if isinstance(p, (list, tuple)) and len(p) == 2 and _may_backtrack(p[1])]
        if risky:  # a file's metadata must not be able to hang the reader (catastrophic backtracking)
            warnings.warn(f"ignoring the layer-group rules stored in the checkpoint: {risky[0]!r:.80} could take "
                          "exponential time to match; using automatic groups (pass --group to choose)", stacklevel=2)
            return None
        return cls.from_pairs(pairs, source=f"metadata {GROUPS_METADATA_KEY}")

    def group_of(self, name: str) -> str:
        for group, pattern in self.rules:
            if pattern.search(name):
                return group
        return OTHER

    def order(self) -> list[str]:
        """Group names in rule order, then ``other``; each once."""
        return list(dict.fromkeys([*(group for group, _ in self.rules), OTHER]))

    def to_metadata(self) -> dict[str, str]:
        return {GROUPS_METADATA_KEY: json.dumps([[g, p.pattern] for g, p in self.rules])}


_NESTED_QUANTIFIER = re.compile(r"\((?:[^()\\]|\\.)*[+*}|](?:[^()\\]|\\.)*\)\s*[+*{?]")


def _may_backtrack(pattern: object) -> bool:
    """A stored pattern that is long, nests quantifiers (``(a+)+``) or uses back-references."""
    if not isinstance(pattern, str):
        return False
    return len(pattern) > 500 or bool(_NESTED_QUANTIFIER.search(pattern)) or bool(re.search(r"\\[1-9]", pattern))


def _natural_key(text: str) -> tuple[object, ...]:
    """``"h.10.w"`` -> ``("h.", 10, ".w")``; the text parts are interned (a million groups share a few)."""
    return tuple(int(part) if part.isdigit() else sys.intern(part) for part in _DIGITS.split(text))


def assign_groups(names: Sequence[str], rules: GroupRules | None) -> tuple[dict[str, str], list[str]]:
    """``(name -> group, groups in display order)``; groups without members are dropped.

    Linear in the number of names (plus sorting the distinct groups once); names of one group
    share one string.
    """
    group_of = auto_group if rules is None else rules.group_of
    interned: dict[str, str] = {}
    mapping = {n: interned.setdefault(g, g) for n in names for g in (group_of(n),)}
    if rules is None:
        order = sorted(interned, key=_natural_key)
    else:
        order = [g for g in rules.order() if g in interned]
    return mapping, order
