"""DPT of a small transformer LM sharded with FSDP2, then ``dptmerge analyze`` and ``dptmerge merge``.

Two synthetic next-token tasks share one vocabulary: ``up`` continues sequences that count up by 1
(mod the vocabulary), ``skip`` sequences that count up by 3. A tiny GPT (token and position
embeddings, pre-norm blocks, one LM head) is pretrained briefly on random tokens (Theta_0), then
trained with DPT on both tasks, every parameter in the scope and the copies sharded by
``fully_shard`` over the ranks (``sharding="fsdp"``): the masks are the exact top-K of a single
process, whatever the number of ranks. Rank 0 then runs, on the materials it saved,

    dptmerge analyze --base OUT/base.safetensors OUT/up.safetensors OUT/skip.safetensors --json
    dptmerge merge --method task_arithmetic --lambda 1 --base OUT/base.safetensors
        --mask up=OUT/up.mask.safetensors --mask skip=OUT/skip.mask.safetensors
        OUT/up.safetensors OUT/skip.safetensors -o OUT/merged.safetensors

and reports every model's next-token accuracy on both tasks (``OUT/report.json``). A run at the default
size (2 CPU processes, 2026-12-17) printed: base 0.032 / 0.028 (up / skip), material ``up`` 1.000 /
0.000, material ``skip`` 0.000 / 1.000, merged 0.506 / 0.595: each material learns its task, and the
merge of the two disjoint task vectors keeps about half of each.

    torchrun --standalone --nproc-per-node 2 examples/dpt_fsdp.py --out runs/fsdp           # ~30 s on 2 CPU cores
    torchrun --standalone --nproc-per-node 2 examples/dpt_fsdp.py --out runs/fsdp --small   # seconds
    python examples/dpt_fsdp.py --out runs/fsdp --small     # one process (a world of one rank)
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from mergekit_dpt.dpt import DPTTrainer, init_from_env
from mergekit_dpt.io import open_checkpoint

TASKS = {"up": 1, "skip": 3}  # task -> stride of its sequences


@dataclass(frozen=True)
class Config:
    vocab: int = 31  # tokens (odd, so that shards are uneven)
    width: int = 48  # residual width
    heads: int = 4
    blocks: int = 4
    seq: int = 12  # context length
    batch: int = 32  # global batch (split over the ranks)
    steps: int = 60  # DPT steps (half of them grow the masks)
    share: float = 0.25  # each task's share of the parameters
    lr: float = 3e-3


SMALL = Config(width=24, heads=2, blocks=2, batch=8, steps=12)


class Block(nn.Module):
    def __init__(self, cfg: Config) -> None:
        super().__init__()
        self.heads = cfg.heads
        self.ln1, self.ln2 = nn.LayerNorm(cfg.width), nn.LayerNorm(cfg.width)
        self.qkv, self.proj = nn.Linear(cfg.width, 3 * cfg.width), nn.Linear(cfg.width, cfg.width)
        self.mlp = nn.Sequential(nn.Linear(cfg.width, 4 * cfg.width), nn.GELU(), nn.Linear(4 * cfg.width, cfg.width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(c, dim=2)  # (b, t, c) each
        q, k, v = (z.view(b, t, self.heads, c // self.heads).transpose(1, 2) for z in (q, k, v))  # (b, h, t, c/h)
        y = nn.functional.scaled_dot_product_attention(q, k, v, is_causal=True).transpose(1, 2).reshape(b, t, c)
        x = x + self.proj(y)
        return x + self.mlp(self.ln2(x))


class TinyGPT(nn.Module):
    def __init__(self, cfg: Config) -> None:
        super().__init__()
        self.tok, self.pos = nn.Embedding(cfg.vocab, cfg.width), nn.Embedding(cfg.seq, cfg.width)
        self.blocks = nn.ModuleList(Block(cfg) for _ in range(cfg.blocks))
        self.ln, self.head = nn.LayerNorm(cfg.width), nn.Linear(cfg.width, cfg.vocab)

    def forward(self, idx: torch.Tensor) -> torch.Tensor:  # (b, t) -> logits (b, t, vocab)
        x = self.tok(idx) + self.pos(torch.arange(idx.shape[1], device=idx.device))
        for block in self.blocks:
            x = block(x)
        return self.head(self.ln(x))


def sequences(cfg: Config, stride: int, n: int, seed: int) -> torch.Tensor:
    """(n, seq + 1) tokens counting up by ``stride`` mod vocab from random starts."""
    starts = torch.randint(0, cfg.vocab, (n, 1), generator=torch.Generator().manual_seed(seed))
    return (starts + stride * torch.arange(cfg.seq + 1)) % cfg.vocab


def lm_loss(model: nn.Module, seqs: torch.Tensor) -> torch.Tensor:
    logits = model(seqs[:, :-1])
    return nn.functional.cross_entropy(logits.reshape(-1, logits.shape[-1]).float(), seqs[:, 1:].reshape(-1))


def accuracy(model: nn.Module, seqs: torch.Tensor) -> float:
    with torch.no_grad():
        return float((model(seqs[:, :-1]).argmax(-1) == seqs[:, 1:]).float().mean())


def theta0(cfg: Config) -> TinyGPT:
    """A briefly pretrained model (random token streams), the same on every rank."""
    torch.manual_seed(0)
    model = TinyGPT(cfg)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        opt.zero_grad()
        lm_loss(model, torch.randint(0, cfg.vocab, (cfg.batch, cfg.seq + 1), generator=gen)).backward()
        opt.step()
    return model


def train(cfg: Config, out: Path) -> None:
    """DPT with FSDP2 on every rank; every rank takes part in ``save`` (one tensor gathered at a time),
    rank 0 writes the materials into ``out``. The model passed in is not kept by the trainer."""
    rank, world = dist.get_rank(), dist.get_world_size()
    local = cfg.batch // world
    batches = {t: [sequences(cfg, s, cfg.batch, seed=10 * i + s)[rank * local : (rank + 1) * local]
                   for i in range(cfg.steps)] for t, s in TASKS.items()}
    trainer = DPTTrainer(theta0(cfg), dict.fromkeys(TASKS, lm_loss), allocation=dict.fromkeys(TASKS, cfg.share),
                         lr=cfg.lr, sharding="fsdp", progress=False)
    trainer.fit(batches, epochs=1).save(out)


def dptmerge(*args: str) -> str:
    proc = subprocess.run([sys.executable, "-m", "mergekit_dpt.cli", *args], capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"dptmerge {' '.join(args)} failed:\n{proc.stderr}")
    return proc.stdout


def evaluate(cfg: Config, out: Path) -> dict[str, Any]:
    """Analyse and merge the materials with the CLI, then score every model on both tasks."""
    files = [str(out / f"{t}.safetensors") for t in TASKS]
    base = str(out / "base.safetensors")
    overlap = json.loads(dptmerge("analyze", "--base", base, "--k", "1,10,50", "--json", *files))
    masks = [a for t in TASKS for a in ("--mask", f"{t}={out / f'{t}.mask.safetensors'}")]
    dptmerge("merge", "--method", "task_arithmetic", "--lambda", "1", "--base", base, *masks, *files,
             "-o", str(out / "merged.safetensors"))
    tests = {t: sequences(cfg, s, 256, seed=999) for t, s in TASKS.items()}
    scores = {}
    for label in ("base", *TASKS, "merged"):
        model = TinyGPT(cfg)
        with open_checkpoint(out / f"{label}.safetensors") as ckpt:
            model.load_state_dict({k: ckpt.get_tensor(k) for k in ckpt.keys()})
        scores[label] = {t: accuracy(model.eval(), seqs) for t, seqs in tests.items()}
    return {"overlap": overlap, "accuracy": scores}


def render(report: dict[str, Any]) -> str:
    lines = ["next-token accuracy   " + "  ".join(f"{t:>6}" for t in TASKS)]
    for label, acc in report["accuracy"].items():
        lines.append(f"  {label:<19} " + "  ".join(f"{acc[t]:6.3f}" for t in TASKS))
    return "\n".join(lines)


def _init() -> bool:
    """torchrun's process group, or a group of this one process; returns whether we created a file store."""
    if init_from_env("gloo"):
        return False
    store = dist.FileStore(os.path.join(tempfile.mkdtemp(prefix="dpt_fsdp_"), "store"), 1)
    dist.init_process_group("gloo", store=store, rank=0, world_size=1)
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--small", action="store_true", help="a tiny configuration (seconds)")
    args = parser.parse_args(argv)
    cfg = SMALL if args.small else Config()
    torch.set_num_threads(1)
    _init()
    train(cfg, args.out)
    main_rank = dist.get_rank() == 0
    dist.destroy_process_group()
    if main_rank:
        report = evaluate(cfg, args.out)
        (args.out / "report.json").write_text(json.dumps(report, indent=2, sort_keys=True) + "\n")
        print(render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
