"""An FSDP2-sharded DPT run of a few small transformer blocks, for the 2-process (torchrun, gloo) test.

    python -m torch.distributed.run --standalone --nproc_per_node=2 _fsdp_child.py OUT
    python -m torch.distributed.run --standalone --nproc_per_node=2 _fsdp_child.py OUT --state S [--kill-at N]

Each rank gets one half of every global batch; the single-process reference (``run_reference``)
feeds both halves as two chunks of one batch (the mean of the halves' mean losses), which is the
gradient FSDP's reduce-scatter averages. One launch runs four times: fp32 into ``OUT/fp32``, with
bf16 mixed precision (fp32 reduce) into ``OUT/bf16``, with ``allocation="auto"`` into ``OUT/auto``,
with ``outside="shared"`` into ``OUT/shared``; then :func:`joint_reasoning` with fixed masks
(:func:`joint_masks`) into ``OUT/joint`` (``state.safetensors``, ``losses.json``).
With ``--state`` it runs the fp32 run with a sharded state every 2 steps, rank 0 SIGKILLing itself
after step ``--kill-at`` (rerun, it resumes), then the same run uninterrupted. The vocabulary (13
rows) and MLP width (21) are odd, so dim-0 shards are uneven: rank 0 holds ``ceil(d0 / 2)`` rows,
rank 1 the rest. Rank 0 also writes ``theta0_check.json`` into each output: per task and scoped
tensor, whether every coordinate outside the task's mask equals Theta_0 bit for bit on each rank's
local shard.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from pathlib import Path
from typing import Any

import torch
from torch import nn

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from mergekit_dpt.dpt import DPTResult, DPTTrainer, JointResult, StepInfo, init_from_env, joint_reasoning  # noqa: E402
from mergekit_dpt.dpt.sharding import FSDP, local  # noqa: E402

VOCAB, WIDTH, HEADS, MLP, BLOCKS, SEQ = 13, 14, 2, 21, 3, 6
EPOCHS = 2


class Block(nn.Module):
    """Pre-norm causal self-attention and MLP (nanoGPT's block, tiny)."""

    def __init__(self) -> None:
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(WIDTH), nn.LayerNorm(WIDTH)
        self.qkv = nn.Linear(WIDTH, 3 * WIDTH)
        self.proj = nn.Linear(WIDTH, WIDTH)
        self.up, self.down = nn.Linear(WIDTH, MLP), nn.Linear(MLP, WIDTH)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        q, k, v = self.qkv(self.ln1(x)).split(WIDTH, dim=2)  # (b, t, WIDTH) each
        q, k, v = (z.view(b, t, HEADS, WIDTH // HEADS).transpose(1, 2) for z in (q, k, v))  # (b, h, t, hd)
        att = torch.nn.functional.scaled_dot_product_attention(q, k, v, is_causal=True)
        x = x + self.proj(att.transpose(1, 2).reshape(b, t, WIDTH))
        return x + self.down(torch.tanh(self.up(self.ln2(x))))


class TinyLM(nn.Module):
    """Token embedding, BLOCKS blocks, and one LM head per task (``head_a``, ``head_b``)."""

    def __init__(self, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.tok = nn.Embedding(VOCAB, WIDTH)
        self.blocks = nn.ModuleList(Block() for _ in range(BLOCKS))
        self.head_a, self.head_b = nn.Linear(WIDTH, VOCAB), nn.Linear(WIDTH, VOCAB)

    def forward(self, idx: torch.Tensor) -> torch.Tensor:
        x = self.tok(idx)
        for block in self.blocks:
            x = block(x)
        return x


def lm_loss(head: str) -> Any:
    """Next-token cross-entropy through ``head``, over a list of chunks (the mean of their means)."""

    def loss(model: nn.Module, chunks: list[torch.Tensor]) -> torch.Tensor:
        total = torch.zeros(())
        for seq in chunks:
            logits = getattr(model, head)(model(seq[:, :-1]))
            total = total + nn.functional.cross_entropy(logits.reshape(-1, VOCAB).float(), seq[:, 1:].reshape(-1))
        return total / len(chunks)

    loss.__name__ = f"loss_{head}"
    return loss


def global_batches(task: str, rank: int | None) -> list[list[torch.Tensor]]:
    """Four global batches of 2 x 3 sequences (task a counts up, task b down, mod VOCAB, random
    starts): both halves as chunks (rank None) or rank's half."""
    gen = torch.Generator().manual_seed(1 if task == "a" else 2)
    step = 1 if task == "a" else -1
    out = []
    for _ in range(4):
        starts = torch.randint(0, VOCAB, (6, 1), generator=gen)
        seqs = (starts + step * torch.arange(SEQ + 1)) % VOCAB
        halves = [seqs[:3], seqs[3:]]
        out.append(halves if rank is None else [halves[rank]])
    return out


def trainer(sharding: Any = "none", allocation: Any = None, outside: str = "own") -> DPTTrainer:
    """Forced overlap 0.1, except under ``allocation="auto"`` (0: there the tasks' new coordinates of a
    step are one batch, :func:`mergekit_dpt.select.sharded_batch`)."""
    tasks = {"a": lm_loss("head_a"), "b": lm_loss("head_b")}
    return DPTTrainer(TinyLM(), tasks, scope=r"^(tok|blocks)\.", allocation=allocation or {"a": 0.3, "b": 0.3},
                      forced_overlap=0.0 if allocation == "auto" else 0.1, lr={"a": 0.01, "b": 0.02},
                      train_mode=False, progress=False, sharding=sharding, outside=outside)


def joint_masks() -> dict[str, torch.Tensor]:
    """Fixed masks for joint reasoning: about half of every tensor of the blocks and the embedding,
    ``blocks.0.qkv.weight`` whole (a tensor that must stay frozen), the heads free. The key part of
    every qkv bias is covered: its exact gradient is zero (softmax ignores a shift shared by all
    keys), and Adam would turn the float noise there into lr-sized steps that depend on the order of
    the sums, i.e. on the world size."""
    gen = torch.Generator().manual_seed(3)
    out = {}
    for name, param in TinyLM().named_parameters():
        if name.startswith(("tok.", "blocks.")):
            out[name] = torch.rand(param.shape, generator=gen) < 0.5
            if name.endswith("qkv.bias"):
                out[name][WIDTH : 2 * WIDTH] = True
    out["blocks.0.qkv.weight"] = torch.ones_like(out["blocks.0.qkv.weight"])
    return out


def joint_loss(model: nn.Module, chunks: list[torch.Tensor]) -> torch.Tensor:
    return lm_loss("head_a")(model, chunks) + lm_loss("head_b")(model, chunks)


def run_joint(rank: int | None, sharding: Any = "none") -> JointResult:
    """Joint reasoning over the masks of :func:`joint_masks` on task a's batches (rank None: one process)."""
    return joint_reasoning(TinyLM(), [joint_masks()], joint_loss, global_batches("a", rank), epochs=EPOCHS,
                           lr=0.01, sharding=sharding)


def loaders(rank: int | None) -> dict[str, list[list[torch.Tensor]]]:
    return {t: global_batches(t, rank) for t in ("a", "b")}


def run_reference(allocation: Any = None, outside: str = "own") -> DPTResult:
    """The single-process run the 2-process run must reproduce."""
    return trainer(allocation=allocation, outside=outside).fit(loaders(None), epochs=EPOCHS)


def _outside_equal(t: DPTTrainer) -> dict[str, bool]:
    """Per task and tensor: every local coordinate outside M_t equals Theta_0's shard, bit for bit."""
    out = {}
    for task, c in t.copies.items():
        for name, param in c.scoped.items():
            data, anchor, mask = local(param.detach()), t.anchors[name], t.masks.masks[task][name]
            width = torch.int32 if data.dtype == torch.float32 else torch.int16
            same = data.view(width) == anchor.view(width)
            out[f"{task}/{name}"] = bool((same | mask).all())
    return out


def run_fsdp(out: Path, options: FSDP, allocation: Any = None, outside: str = "own") -> None:
    """The run into ``out``, with ``theta0_check.json`` and ``batches.json``: per batch of the step's
    requests given to :func:`~mergekit_dpt.select.sharded_batch`, how many it got and answered."""
    import mergekit_dpt.dpt.sharding as shd

    batches, batch = [], shd.sharded_batch

    def counted(requests: Any, names: Any, comm: Any) -> Any:
        answers = batch(requests, names, comm)
        batches.append((len(requests), len(answers)))
        return answers

    shd.sharded_batch = counted  # type: ignore[assignment]
    try:
        t = trainer(options, allocation, outside)
        result = t.fit(loaders(torch.distributed.get_rank()), epochs=EPOCHS)
    finally:
        shd.sharded_batch = batch
    checks = [None] * torch.distributed.get_world_size()
    torch.distributed.all_gather_object(checks, _outside_equal(t))
    result.save(out)
    if torch.distributed.get_rank() == 0:
        (out / "theta0_check.json").write_text(json.dumps(checks))
        (out / "batches.json").write_text(json.dumps(batches))


def run_resumable(out: Path, state: Path, kill_at: int | None) -> None:
    """The fp32 run with a sharded state (``out/resumed``, and ``out/steps.json``: the steps this
    launch ran), then the same run uninterrupted and without a state (``out/uninterrupted``)."""
    steps = []

    def on_step(info: StepInfo) -> None:
        steps.append(info.step)
        if kill_at is not None and info.step == kill_at and torch.distributed.get_rank() == 0:
            os.kill(os.getpid(), signal.SIGKILL)

    rank = torch.distributed.get_rank()
    result = trainer(FSDP()).fit(loaders(rank), epochs=EPOCHS, state_path=state, state_every=2, on_step=on_step)
    result.save(out / "resumed")
    trainer(FSDP()).fit(loaders(rank), epochs=EPOCHS).save(out / "uninterrupted")
    if rank == 0:
        (out / "steps.json").write_text(json.dumps(steps))


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("out", type=Path)
    parser.add_argument("--state", type=Path)
    parser.add_argument("--kill-at", type=int)
    args = parser.parse_args()
    torch.set_num_threads(1)
    init_from_env("gloo")
    if args.state is not None:
        run_resumable(args.out, args.state, args.kill_at)
        torch.distributed.destroy_process_group()
        return 0
    from torch.distributed.fsdp import MixedPrecisionPolicy

    run_fsdp(args.out / "fp32", FSDP())
    bf16 = MixedPrecisionPolicy(param_dtype=torch.bfloat16, reduce_dtype=torch.float32)
    run_fsdp(args.out / "bf16", FSDP(mixed_precision=bf16))
    run_fsdp(args.out / "auto", FSDP(), "auto")
    run_fsdp(args.out / "shared", FSDP(), outside="shared")
    joint = run_joint(torch.distributed.get_rank(), FSDP())
    state = joint.state_dict()  # gathered on every rank
    if torch.distributed.get_rank() == 0:
        from mergekit_dpt.io import save_file

        save_file(state, args.out / "joint" / "state.safetensors")
        (args.out / "joint" / "losses.json").write_text(json.dumps(joint.losses))
    torch.distributed.destroy_process_group()
    return 0


if __name__ == "__main__":
    sys.exit(main())
