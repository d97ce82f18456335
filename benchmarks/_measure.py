"""Measurement helpers shared by the benchmark scripts: wall time and peak RSS of a subprocess."""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Run:
    wall_s: float
    peak_rss_mib: float
    stdout: str


def run_measured(cmd: list[str], env: dict[str, str] | None = None) -> Run:
    """Run ``cmd``; wall time and the child's peak RSS (ru_maxrss of the waited child)."""
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - start
    out = proc.stdout.read() if proc.stdout else ""
    err = proc.stderr.read() if proc.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{err[-4000:]}")
    return Run(wall, usage.ru_maxrss / 1024, out)


def python_cmd(code: str) -> list[str]:
    return [sys.executable, "-c", code]


def machine() -> str:
    cpu = "unknown CPU"
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    import torch

    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return (f"{platform.node()}: {os.cpu_count()} cores ({cpu}), {mem:.0f} GiB RAM, Python "
            f"{platform.python_version()}, torch {torch.__version__}, {torch.get_num_threads()} torch threads")


def add_llama_arguments(ap: argparse.ArgumentParser) -> None:
    """The size of the Llama-style model the merge benchmarks build (default: about 220M parameters)."""
    ap.add_argument("--hidden", type=int, default=1024)
    ap.add_argument("--layers", type=int, default=12)
    ap.add_argument("--intermediate", type=int, default=2816)
    ap.add_argument("--vocab", type=int, default=32000)
    ap.add_argument("--heads", type=int, default=16)
