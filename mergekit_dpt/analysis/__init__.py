"""Skill-conflict analysis: activation masks, Overlap(K), layer-group categories, as data."""

from mergekit_dpt.analysis.api import DEFAULT_K, analyze, parse_k_list
from mergekit_dpt.analysis.report import AnalysisReport, GroupCounts, KResult, PairCounts
from mergekit_dpt.groups import GroupRules, assign_groups, auto_group

__all__ = [
    "DEFAULT_K",
    "AnalysisReport",
    "GroupCounts",
    "GroupRules",
    "KResult",
    "PairCounts",
    "analyze",
    "assign_groups",
    "auto_group",
    "parse_k_list",
]
