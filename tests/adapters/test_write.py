"""save_lora: low-rank extraction into a PEFT folder that peft loads, with Eckart-Young errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mergekit_dpt.adapters import open_adapter, save_lora
from mergekit_dpt.adapters.lowrank import factorize
from mergekit_dpt.errors import OutputError, ParameterError
from mergekit_dpt.io import open_checkpoint
from mergekit_dpt.taskvector import DictStore, TaskVector
from tests.adapters.loras import VOCAB, load_base, load_peft_strict, save_base

pytest.importorskip("peft")


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_base(tmp_path_factory.mktemp("base") / "base")


def low_rank_tau(base: Path, rank: int, seed: int = 3) -> dict[str, torch.Tensor]:
    """A dense delta of rank ``rank`` on every projection, a norm change, zeros elsewhere."""
    gen = torch.Generator().manual_seed(seed)
    tau = {}
    with open_checkpoint(base) as ckpt:
        for key in ckpt.keys():
            rows, *cols = ckpt.shape(key)
            if "proj" in key:
                tau[key] = 0.1 * torch.randn(rows, rank, generator=gen) @ torch.randn(rank, cols[0], generator=gen)
            else:
                tau[key] = torch.zeros(ckpt.shape(key))
    tau["model.norm.weight"] = 0.1 * torch.randn(tau["model.norm.weight"].shape, generator=gen)
    return tau


def tail_error(delta: torch.Tensor, rank: int) -> float:
    s = torch.linalg.svdvals(delta.double())
    return float((s[rank:] ** 2).sum().sqrt() / (s**2).sum().sqrt())


def test_round_trip_at_the_true_rank(base: Path, tmp_path: Path) -> None:
    tau = low_rank_tau(base, rank=3)
    with open_checkpoint(base) as ckpt:
        report = save_lora(TaskVector.from_dict(tau), ckpt, tmp_path / "adapter", rank=3)
        assert report.total_error < 1e-5
        assert {t.route for t in report.tensors if "proj" in t.name} == {"lora"}
        assert report.modules_to_save == ["model.norm"] and report.routed("left_out") == []
        with open_adapter(tmp_path / "adapter", ckpt) as store:  # our own reader agrees
            for key in store.keys():
                assert torch.allclose(store.get_tensor(key), tau[key], rtol=0, atol=1e-5), key
    model = load_peft_strict(base, tmp_path / "adapter")
    dense = load_base(base)
    dense.load_state_dict({k: v + tau[k] for k, v in dense.state_dict().items()})
    tokens = torch.randint(0, VOCAB, (2, 9), generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        assert torch.allclose(model(tokens).logits, dense(tokens).logits, rtol=0, atol=1e-4)


def test_below_the_true_rank_the_error_is_the_eckart_young_optimum(base: Path, tmp_path: Path) -> None:
    tau = low_rank_tau(base, rank=6)
    with open_checkpoint(base) as ckpt:
        report = save_lora(TaskVector.from_dict(tau), ckpt, tmp_path / "adapter", rank=2)
    lora = report.routed("lora")
    assert len(lora) == 14
    for t in lora:
        assert t.rank == 2
        assert t.error == pytest.approx(tail_error(tau[t.name], 2), rel=0.01), t.name
    squares = sum((tail_error(tau[t.name], 2) * float(tau[t.name].norm())) ** 2 for t in lora)
    assert report.total_error == pytest.approx((squares / sum(float(v.norm()) ** 2 for v in tau.values())) ** 0.5,
                                               rel=0.01)


def test_randomized_svd_is_within_one_percent_of_the_optimum_and_deterministic() -> None:
    gen = torch.Generator().manual_seed(5)
    u, _ = torch.linalg.qr(torch.randn(300, 120, generator=gen))
    v, _ = torch.linalg.qr(torch.randn(200, 120, generator=gen))
    s = torch.logspace(0, -3, 120)
    delta = (u * s) @ v.T
    first = factorize(delta, 8, seed=1, name="w")
    assert not first.exact_svd
    assert first.error == pytest.approx(tail_error(delta, 8), rel=0.01)
    again = factorize(delta, 8, seed=1, name="w")
    assert torch.equal(first.a, again.a) and torch.equal(first.b, again.b)


def test_min_energy_picks_ranks_per_tensor_and_writes_rank_pattern(base: Path, tmp_path: Path) -> None:
    tau = low_rank_tau(base, rank=2)
    tau["model.layers.0.mlp.up_proj.weight"] = low_rank_tau(base, rank=5, seed=9)["model.layers.0.mlp.up_proj.weight"]
    with open_checkpoint(base) as ckpt:
        report = save_lora(TaskVector.from_dict(tau), ckpt, tmp_path / "adapter", rank=8, min_energy=0.999999)
    ranks = {t.name: t.rank for t in report.routed("lora")}
    assert ranks.pop("model.layers.0.mlp.up_proj.weight") == 5 and set(ranks.values()) == {2}
    config = json.loads((tmp_path / "adapter" / "adapter_config.json").read_text())
    assert config["r"] == 2 and config["rank_pattern"] == {"model.layers.0.mlp.up_proj": 5}
    assert config["alpha_pattern"] == {"model.layers.0.mlp.up_proj": 5}
    model = load_peft_strict(base, tmp_path / "adapter")
    merged = model.merge_and_unload().state_dict()
    before = load_base(base).state_dict()
    for key, value in tau.items():
        assert torch.allclose(merged[key] - before[key], value, rtol=0, atol=1e-5), key


def test_routing_rule_for_biases_embeddings_and_untouched_tensors(tmp_path: Path) -> None:
    weights = {"enc.lin.weight": torch.randn(6, 4), "enc.lin.bias": torch.randn(6),
               "tok_embed.weight": torch.randn(9, 4), "blk.ln.weight": torch.ones(4), "blk.ln.bias": torch.zeros(4),
               "head.weight": torch.randn(3, 4)}
    tau = {k: torch.zeros_like(v) for k, v in weights.items()}
    tau["enc.lin.weight"] = torch.randn(6, 1) @ torch.randn(1, 4)
    tau["enc.lin.bias"] = torch.randn(6)
    tau["tok_embed.weight"] = torch.randn(9, 4)
    tau["blk.ln.weight"] = torch.randn(4)
    base = DictStore(weights, "<base>")
    report = save_lora(TaskVector.from_dict(tau), base, tmp_path / "adapter", rank=1)
    routes = {t.name: t.route for t in report.tensors}
    assert routes == {"enc.lin.weight": "lora", "enc.lin.bias": "left_out", "tok_embed.weight": "modules_to_save",
                      "blk.ln.weight": "modules_to_save", "blk.ln.bias": "unchanged", "head.weight": "unchanged"}
    assert report.modules_to_save == ["blk.ln", "tok_embed"]
    with open_checkpoint(tmp_path / "adapter" / "adapter_model.safetensors") as written:
        assert torch.equal(written.get_tensor("base_model.model.blk.ln.bias"), weights["blk.ln.bias"])  # whole module
        assert torch.equal(written.get_tensor("base_model.model.blk.ln.weight"), weights["blk.ln.weight"] + tau[
            "blk.ln.weight"])
    left = report.routed("left_out")[0]
    assert "LoRA target" in left.reason and left.error == 1.0
    expected = (float(tau["enc.lin.bias"].norm()) ** 2 / sum(float(v.norm()) ** 2 for v in tau.values())) ** 0.5
    assert report.total_error == pytest.approx(expected, rel=1e-4)


def test_bad_outputs_write_nothing(base: Path, tmp_path: Path) -> None:
    tau = low_rank_tau(base, rank=1)
    vector = TaskVector.from_dict(tau)
    foreign = tmp_path / "theirs"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with open_checkpoint(base) as ckpt:
        with pytest.raises(OutputError, match=r"notes\.txt"):
            save_lora(vector, ckpt, foreign, rank=1)
        with pytest.raises(OutputError, match="folder"):
            save_lora(vector, ckpt, tmp_path / "x.safetensors", rank=1)
        with pytest.raises(OutputError, match="input"):
            save_lora(vector, ckpt, base, rank=1)
        with pytest.raises(ParameterError, match="rank"):
            save_lora(vector, ckpt, tmp_path / "zero", rank=0)
        with pytest.raises(ParameterError, match="every tensor"):
            save_lora(TaskVector.from_dict({k: torch.zeros_like(v) for k, v in tau.items()}), ckpt, tmp_path / "z")
        save_lora(vector, ckpt, tmp_path / "ours", rank=1)
        save_lora(vector, ckpt, tmp_path / "ours", rank=1)  # our own folder is replaced
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ours", "theirs"]
    assert (foreign / "notes.txt").read_text() == "mine"


def test_same_inputs_and_seed_give_identical_bytes(base: Path, tmp_path: Path,
                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "1700000000")
    tau = low_rank_tau(base, rank=3)
    with open_checkpoint(base) as ckpt:
        for name in ("one", "two"):
            save_lora(TaskVector.from_dict(tau), ckpt, tmp_path / name, rank=2, seed=7,
                      metadata={"mergekit_dpt": json.dumps({"kind": "merge", "method": "ties"})})
    for file in ("adapter_model.safetensors", "adapter_config.json"):
        assert (tmp_path / "one" / file).read_bytes() == (tmp_path / "two" / file).read_bytes()
    with open_checkpoint(tmp_path / "one" / "adapter_model.safetensors") as written:
        record = json.loads(written.metadata()["mergekit_dpt"])
    assert record["kind"] == "merge" and record["lora"]["rank"] == 2 and record["lora"]["seed"] == 7
