"""DPT on a small non-motion model: train -> analyze -> merge, end to end.

Two synthetic regression tasks share an MLP trunk, each with its own head; task a depends on the
first half of the input features, task b on the second half. The script

1. pretrains the model jointly on both tasks (Theta_0);
2. fine-tunes two plain copies, one per task (every parameter; the single-task models);
3. runs DPT from Theta_0 (scope: the trunk, 50:50 allocation, growth 1:1; heads train with their task);
4. analyses both pairs of materials with ``mergekit_dpt.analysis.analyze`` (Overlap(K) over the trunk):
   0 at every K for DPT by construction, clearly positive for the plain copies;
5. merges each pair with Sparse Merging (``mergekit_dpt.merge.merge("sparse", ...)``),
   Theta_0 + sum_t M_t^(K) * tau_t (top-K% of |tau_t|; K = 100 is plain task arithmetic), and
   compares every model on held-out data: MSE relative to the target variance, and the share of the
   single-task model's improvement over Theta_0 that a model keeps (100% = as good as the single-task
   model, 0% = no better than Theta_0, negative = worse).

    python examples/dpt_any_module.py            # about 15 seconds on one CPU core
    python examples/dpt_any_module.py --small    # seconds (what tests/dpt/test_example.py runs)
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import torch
from torch import nn

from mergekit_dpt.analysis import analyze
from mergekit_dpt.dpt import DPTTrainer
from mergekit_dpt.io import save_file
from mergekit_dpt.merge import merge

TASKS = ("a", "b")


@dataclass(frozen=True)
class Config:
    n_train: int = 4096  # training samples
    n_test: int = 2048  # held-out samples
    d_in: int = 16  # input features
    width: int = 96  # trunk width
    pretrain_epochs: int = 6  # joint pretraining of Theta_0
    finetune_epochs: int = 16  # plain fine-tuning and DPT, per task
    batch: int = 64
    lr: float = 2e-3  # Adam learning rate of the pretraining
    finetune_lr: float = 5e-4  # Adam learning rate of the plain fine-tuning and of DPT (both tasks)
    allocation: float = 0.5  # DPT share of the trunk per task
    merge_k: tuple[float, ...] = (10.0, 25.0, 50.0, 100.0)  # Sparse Merging mask ratios, percent
    seed: int = 0


SMALL = Config(n_train=1024, n_test=512, width=48, pretrain_epochs=4, finetune_epochs=8, batch=32)


class TrunkNet(nn.Module):
    """A shared MLP trunk and one linear head per task."""

    def __init__(self, d_in: int, width: int) -> None:
        super().__init__()
        self.trunk = nn.Sequential(
            nn.Linear(d_in, width), nn.GELU(), nn.Linear(width, width), nn.GELU(), nn.Linear(width, width), nn.GELU()
        )
        self.head_a = nn.Linear(width, 1)
        self.head_b = nn.Linear(width, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(x)  # (B, width)


def make_data(cfg: Config, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Inputs (n, d_in) and standardised targets (n, 2): task a reads the first half of the features,
    task b the second half, each through two random directions and a nonlinearity."""
    gen = torch.Generator().manual_seed(1000 + cfg.seed)  # the tasks themselves: fixed per seed
    half = cfg.d_in // 2
    w_a = torch.randn(half, 2, generator=gen) / half**0.5
    w_b = torch.randn(cfg.d_in - half, 2, generator=gen) / (cfg.d_in - half) ** 0.5
    x = torch.randn(n, cfg.d_in, generator=torch.Generator().manual_seed(seed))
    z_a, z_b = x[:, :half] @ w_a, x[:, half:] @ w_b  # (n, 2) each
    y_a = torch.sin(2 * z_a[:, 0]) + 0.5 * z_a[:, 1] ** 2
    y_b = torch.tanh(3 * z_b[:, 0]) * z_b[:, 1] + 0.3 * torch.cos(3 * z_b[:, 0])
    y = torch.stack([y_a, y_b], dim=1)
    return x, (y - y.mean(0)) / y.std(0)


def task_loss(column: int) -> Any:
    def loss(model: nn.Module, batch: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        x, y = batch
        head = model.head_a if column == 0 else model.head_b
        return nn.functional.mse_loss(head(model(x)).squeeze(-1), y[:, column])

    return loss


LOSSES = {"a": task_loss(0), "b": task_loss(1)}


def batches(x: torch.Tensor, y: torch.Tensor, size: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    return [(x[i : i + size], y[i : i + size]) for i in range(0, len(x), size)]


def train(model: nn.Module, losses: dict[str, Any], data: list[Any], epochs: int, lr: float) -> nn.Module:
    """Plain training of a copy of ``model`` on the sum of ``losses`` (every parameter)."""
    model = copy.deepcopy(model)
    opt = torch.optim.Adam(model.parameters(), lr=lr, betas=(0.9, 0.99))
    for _ in range(epochs):
        for batch in data:
            opt.zero_grad()
            sum(fn(model, batch) for fn in losses.values()).backward()
            opt.step()
    return model.eval()


@torch.no_grad()
def evaluate(model: nn.Module, x: torch.Tensor, y: torch.Tensor) -> dict[str, float]:
    """Held-out MSE per task relative to the target variance (targets are standardised)."""
    h = model(x)
    return {"a": float(((model.head_a(h).squeeze(-1) - y[:, 0]) ** 2).mean()),
            "b": float(((model.head_b(h).squeeze(-1) - y[:, 1]) ** 2).mean())}


def sparse_merge(base: Path, materials: dict[str, Path], k: float) -> dict[str, torch.Tensor]:
    """Sparse Merging: Theta_0 + sum_t M_t^(K) * tau_t, M_t^(K) the global top-K% of |tau_t|.

    The merge engine restricts a DPT material to the ``<task>.mask.safetensors`` beside it first
    (its task vector is zero outside that mask anyway, apart from coordinates it never owned).
    """
    return merge("sparse", base, [materials[t] for t in TASKS], k=k).to_dict()


def overlap_curve(paths: dict[str, Path], base: Path, ks: tuple[float, ...]) -> dict[float, float]:
    report = analyze(base, [paths["a"], paths["b"]], k=ks, include=r"^trunk\.")
    return {r.k: r.overlap_percent for r in report.results}


def run(cfg: Config, out: Path) -> dict[str, Any]:
    torch.manual_seed(cfg.seed)
    x, y = make_data(cfg, cfg.n_train, seed=cfg.seed)
    x_test, y_test = make_data(cfg, cfg.n_test, seed=cfg.seed + 1)
    data = batches(x, y, cfg.batch)
    theta0 = train(TrunkNet(cfg.d_in, cfg.width), LOSSES, data, cfg.pretrain_epochs, cfg.lr)
    single = {t: train(theta0, {t: LOSSES[t]}, data, cfg.finetune_epochs, cfg.finetune_lr) for t in TASKS}
    share = {t: cfg.allocation for t in TASKS}
    trainer = DPTTrainer(theta0, LOSSES, scope=r"^trunk\.", allocation=share, lr=cfg.finetune_lr, seed=cfg.seed,
                         progress=False)
    result = trainer.fit(data, epochs=cfg.finetune_epochs)
    dpt = result.save(out / "dpt")
    plain = {t: out / f"plain_{t}.safetensors" for t in TASKS}
    for t in TASKS:
        save_file({k: v.detach() for k, v in single[t].state_dict().items()}, plain[t])
    ks = (1.0, 10.0, 25.0, 50.0)
    report: dict[str, Any] = {
        "overlap": {"dpt": overlap_curve(dpt, dpt["base"], ks), "plain": overlap_curve(plain, dpt["base"], ks)},
        "metrics": {
            "theta0": evaluate(theta0, x_test, y_test),
            "single": {t: evaluate(single[t], x_test, y_test)[t] for t in TASKS},  # each on its own task
            "dpt_material": {t: evaluate(trainer.models[t], x_test, y_test)[t] for t in TASKS},
        },
        "summary": result.summary(),
    }
    probe = copy.deepcopy(theta0)
    for k in cfg.merge_k:
        for label, paths in (("dpt", dpt), ("plain", plain)):
            probe.load_state_dict(sparse_merge(dpt["base"], {t: paths[t] for t in TASKS}, k))
            report["metrics"][f"{label}_merged_k{k:g}"] = evaluate(probe, x_test, y_test)
    report["gain_kept"] = gain_kept(report["metrics"])
    return report


def gain_kept(metrics: dict[str, dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per model and task: (MSE(Theta_0) - MSE(model)) / (MSE(Theta_0) - MSE(single-task model))."""
    base, single = metrics["theta0"], metrics["single"]
    return {name: {t: (base[t] - m[t]) / (base[t] - single[t]) for t in m} for name, m in metrics.items()}


def render(report: dict[str, Any]) -> str:
    lines = [report["summary"], "", "Overlap(K) over the trunk, % (intersection over union of top-K% masks):"]
    lines.append("  K:     " + "  ".join(f"{k:>6g}" for k in report["overlap"]["dpt"]))
    for label in ("dpt", "plain"):
        lines.append(f"  {label:6s} " + "  ".join(f"{v:6.2f}" for v in report["overlap"][label].values()))
    lines += ["", "Held-out relative MSE, and the share of the single-task gain over Theta_0 each model keeps:",
              f"  {'model':20s} {'MSE a':>8s} {'MSE b':>8s} {'kept a':>8s} {'kept b':>8s}"]
    for name, values in report["metrics"].items():
        kept = report["gain_kept"][name]
        lines.append(f"  {name:20s} {values['a']:8.4f} {values['b']:8.4f} {kept['a']:8.0%} {kept['b']:8.0%}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--small", action="store_true", help="a few seconds instead of about a minute")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=None, help="keep the checkpoints here (default: a temp dir)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    args = parser.parse_args(argv)
    cfg = replace(SMALL if args.small else Config(), seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        report = run(cfg, args.out or Path(tmp))
    print(json.dumps(report, indent=2) if args.json else render(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
