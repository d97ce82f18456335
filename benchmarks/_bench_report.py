"""The markdown table and machine description of ``bench_merge.py``."""

from __future__ import annotations

import contextlib
import os
import platform
import time
from pathlib import Path
from typing import Any

ORDER = ["floor", "import_torch", "help", "start", "linear", "task_arithmetic", "ties_yaml", "dare_yaml",
         "breadcrumbs", "della", "tswitch", "sparse", "ties", "localize_stitch", "consensus",
         "linear_seq", "ties_yaml_seq", "sparse_seq",
         "mergekit_import", "mergekit_ta", "mergekit_ties", "mergekit_dare", "fusionbench_ties"]
PEER_OF = {"task_arithmetic": "mergekit_ta", "ties_yaml": "mergekit_ties", "dare_yaml": "mergekit_dare",
           "ties": "fusionbench_ties"}
IMPORT_OF = {"mergekit_ta": "mergekit_import", "mergekit_ties": "mergekit_import", "mergekit_dare": "mergekit_import"}


def machine_info() -> dict[str, Any]:
    cpu = ""
    with contextlib.suppress(OSError, StopIteration):
        cpu = next(line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                   if line.startswith("model name"))
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return {"cpu": cpu, "cores": os.cpu_count(), "ram_gib": round(mem, 1), "python": platform.python_version(),
            "load_1min": os.getloadavg()[0], "date_utc": time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime())}


def _ratio(a: float | None, b: float | None) -> str:
    return f"{a / b:.2f}" if a is not None and b else ""


def markdown(label: str, result: dict[str, Any]) -> str:
    """One table: wall (minimum of the rounds), peak RSS, x floor, and x floor after ``import torch``."""
    runs = result["contestants"]
    wall = {k: v["wall_s"] for k, v in runs.items()}
    floor, torch_s = wall.get("floor"), wall.get("import_torch")
    gb = result["file_bytes"] / 1e9
    lines = [f"### {label}: {gb:.2f} GB a file (base + 2 fine-tunes, float32)", "",
             "| contestant | wall | peak RSS | / floor | (wall - import torch) / floor | peer | peer wall "
             "| peer wall without its import | peer / ours |", "|---|---|---|---|---|---|---|---|---|"]
    for name in [n for n in ORDER if n in runs]:
        r = runs[name]
        merging = r["family"] in ("single", "model_wide", "sequential")
        net = r["wall_s"] - torch_s if torch_s is not None and merging else None
        peer = PEER_OF.get(name)
        peer_cells = ["", "", "", ""]
        if peer is not None:
            p = runs.get(peer)
            if p is None:
                peer_cells = [peer, result["not_run"].get(peer, "not run"), "", ""]
            else:
                imp = wall.get(IMPORT_OF.get(peer, ""), p.get("reported", {}).get("import_s"))
                bare = f"{p['wall_s'] - imp:.2f} s" if imp is not None else ""
                peer_cells = [peer, f"{p['wall_s']:.2f} s", bare, _ratio(p["wall_s"], r["wall_s"])]
        lines.append(f"| {name} | {r['wall_s']:.2f} s | {r['peak_rss_mib']:.0f} MiB | {_ratio(r['wall_s'], floor)} "
                     f"| {_ratio(net, floor)} | " + " | ".join(peer_cells) + " |")
    lines += ["", *targets(runs, floor, torch_s)]
    for name, why in result["not_run"].items():
        lines.append(f"\n{name}: {why}")
    for pair, eq in result.get("equality", {}).items():
        lines.append(f"\n{pair}: max |diff| {eq['max_abs_diff']:.3g}, {eq['entries_over_1e-6']:,} of "
                     f"{eq['entries']:,} entries beyond 1e-6"
                     + (f" ({eq['not_at_a_threshold_tie']:,} not at a threshold tie)"
                        if "not_at_a_threshold_tie" in eq else ""))
    return "\n".join(lines) + "\n"


def targets(runs: dict[str, Any], floor: float | None, torch_s: float | None) -> list[str]:
    """The issue's targets, measured: worst ratio to the floor per family, startup over import torch."""
    out = []
    for family, bound in (("single", 1.25), ("model_wide", 1.6)):
        ratios = {k: v["wall_s"] / floor for k, v in runs.items() if v["family"] == family and floor}
        if ratios:
            worst = max(ratios, key=ratios.__getitem__)
            out.append(f"- {family} methods: worst {worst} at {ratios[worst]:.2f} x the floor (target {bound})")
    if torch_s is not None:
        for name in ("help", "start"):
            if name in runs:
                wall = runs[name]["wall_s"]
                out.append(f"- `{name}`: {wall:.2f} s = import torch {wall - torch_s:+.2f} s (target: at most +0.30 s)")
    return out
