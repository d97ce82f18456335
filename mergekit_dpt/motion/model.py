"""The reference unified motion model: a shared encoder with a planning and a prediction decoder.

After Social-Transmotion (Saadatnejad et al., ICLR 2024), reimplemented from a written description
(no code copied; the original is AGPL), extended with a planning decoder as in the DPT paper.
One sample holds A agents over T = obs_len + fut_len steps; agent 0 is the ego (the planner).

1. ``embed``: each agent gets T trajectory tokens, Linear(4 -> d) of its position and step displacement
   at the observed steps and, as placeholders, the last observed token repeated over the future; plus a
   learned time code (first half of the channels) and agent-slot code (second half). Optional cue
   tokens (2D/3D box, 2D/3D pose) at the observed steps, each with its own projection and table.
2. ``local_former`` (L0..L5): each real agent's own tokens, one sequence per agent.
3. ``global_former`` (G0..G2): every agent's T motion tokens (the trajectory tokens) in one sequence.
4. ``plan_decoder`` reads agent 0, ``pred_decoder`` agents 1..A-1: blocks over the agent's T tokens,
   then LayerNorm + Linear(d -> 2) at the future tokens: offsets from the agent's constant-velocity
   extrapolation (``velocity_anchor``, default) or from its last position.

Differences from the original, on purpose: attention masks are bool and exclude padded agents,
missing cues and dropped tokens (the original adds a float mask as a +1 logit bias); padded agents
never enter the local former or the decoders, so no sequence is ever fully masked (no NaN); blocks
are pre-norm; embeddings have no ``max_norm`` (it rewrites weights inside ``forward``). Two aids make
the model trainable in minutes on a CPU (both config switches): tokens carry the step displacement
beside the position, and the decoders predict offsets from a constant-velocity extrapolation.
The state dict holds learned parameters only, named so that the layer groups are plain prefixes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from mergekit_dpt.errors import DataError, ParameterError, reject_unknown
from mergekit_dpt.motion.data.samples import MotionBatch

CUE_DIMS: dict[str, int] = {"box2d": 4, "box3d": 4, "pose2d": 2, "pose3d": 3}  # features per token
POSE_CUES = ("pose2d", "pose3d")  # one token per keypoint and step; boxes: one token per step


@dataclass(frozen=True)
class MotionConfig:
    n_embd: int = 128  # d: width of every token
    n_head: int = 4  # attention heads (n_embd must be divisible by it)
    n_ff: int = 1024  # hidden width of each block's MLP
    n_local: int = 6  # local ("cross-modality") layers L0.., each agent on its own
    n_global: int = 3  # global ("social") layers G0.., all agents' motion tokens together
    n_decoder: int = 2  # blocks in each of the two decoders
    dropout: float = 0.1  # after the embeddings and on each residual branch (not on attention weights)
    obs_len: int = 9  # observed steps (0.4 s each)
    fut_len: int = 12  # planned / predicted steps
    max_agents: int = 64  # agent-slot codes: the most agents (ego + neighbours) a sample may hold
    cues: tuple[str, ...] = ()  # optional modalities, a subset of CUE_DIMS (trajectory is always used)
    n_joints: int = 22  # keypoints per pose cue
    mask_traj: float = 0.1  # training only: drop an observed trajectory token (never the last one)
    mask_joint: float = 0.1  # training only: drop one keypoint token of a pose cue
    mask_modality: float = 0.3  # training only: drop one agent's whole cue modality
    displacement: bool = True  # trajectory tokens also carry the step displacement (x_t - x_{t-1});
    #   the original embeds positions only
    velocity_anchor: bool = True  # decoders add offsets to a constant-velocity extrapolation (else: to
    #   the last position); with the zero-initialised heads an untrained model is the CV baseline

    def __post_init__(self) -> None:
        if self.n_embd % self.n_head or self.n_embd % 2:
            raise ParameterError(f"n_embd={self.n_embd} must be even and divisible by n_head={self.n_head}")
        unknown = [c for c in self.cues if c not in CUE_DIMS]
        if unknown:
            raise ParameterError(f"unknown cue(s) {unknown}; known: {sorted(CUE_DIMS)}")
        for name in ("mask_traj", "mask_joint", "mask_modality", "dropout"):
            if not 0.0 <= getattr(self, name) < 1.0:
                raise ParameterError(f"{name}={getattr(self, name)} must lie in [0, 1)")
        if min(self.n_local, self.n_global, self.n_decoder, self.obs_len - 1, self.fut_len) < 1:
            raise ParameterError("layer counts, fut_len and obs_len - 1 must be positive")
        if min(self.n_embd, self.n_head, self.n_ff, self.max_agents, self.n_joints) < 1:
            raise ParameterError("n_embd, n_head, n_ff, max_agents and n_joints must be positive")

    @property
    def seq_len(self) -> int:
        """Trajectory tokens per agent (obs_len + fut_len)."""
        return self.obs_len + self.fut_len

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, raw: dict[str, Any]) -> MotionConfig:
        """The config of :meth:`to_dict`; ParameterError on an unknown key or a value of the wrong type."""
        if not isinstance(raw, dict):
            raise ParameterError(f"a MotionConfig is a JSON object, got {type(raw).__name__}")
        reject_unknown(raw, (f.name for f in fields(cls)), "MotionConfig key(s)")
        values = dict(raw)
        for f in fields(cls):
            if f.name in values and not _fits(values[f.name], f.default):
                raise ParameterError(f"MotionConfig {f.name}={values[f.name]!r}: expected a value like {f.default!r}")
        if "cues" in values:
            values["cues"] = tuple(values["cues"])
        return cls(**values)


def _fits(value: Any, default: Any) -> bool:
    """Whether a JSON ``value`` has the type of a field whose default is ``default``."""
    if isinstance(default, tuple):
        return isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value)
    if isinstance(default, bool) or isinstance(value, bool):
        return isinstance(value, bool) and isinstance(default, bool)
    if isinstance(default, float):
        return isinstance(value, (int, float))
    return isinstance(value, type(default))


PRESETS: dict[str, dict[str, int]] = {
    "paper": {},  # the paper's backbone: d=128, 4 heads, ff 1024, 6 + 3 layers
    "small": {"n_embd": 64, "n_ff": 512, "n_decoder": 1},  # ~0.9M, like the paper's capacity study
    "tiny": {"n_embd": 32, "n_head": 2, "n_ff": 64, "n_local": 2, "n_global": 1, "n_decoder": 1},
}


def preset(name: str, **overrides: Any) -> MotionConfig:
    """The named configuration (``paper``, ``small``, ``tiny``) with some fields replaced."""
    if name not in PRESETS:
        raise ParameterError(f"unknown model config {name!r}; choose one of {sorted(PRESETS)}")
    return MotionConfig(**{**PRESETS[name], **overrides})


def weight_count(cfg: MotionConfig) -> int:
    """The entries of the weight matrices and embeddings of ``UnifiedMotionModel(cfg)``, biases and norms
    left out: a lower bound of its ``num_params()``, cheap enough to check a config before building it."""
    d, half = cfg.n_embd, cfg.n_embd // 2
    block = 4 * d * d + 2 * d * cfg.n_ff  # c_attn, attn c_proj, c_fc, mlp c_proj
    blocks = cfg.n_local + cfg.n_global + 2 * cfg.n_decoder
    embed = (4 if cfg.displacement else 2) * d + cfg.seq_len * half + cfg.max_agents * (d - half)
    cues = sum(CUE_DIMS[c] * d + cfg.obs_len * (cfg.n_joints if c in POSE_CUES else 1) * d for c in cfg.cues)
    return blocks * block + embed + cues + 2 * 2 * d  # + the two heads


class MotionOutput(NamedTuple):
    plan: Tensor  # (B, fut_len, 2) ego future, in the sample's coordinates
    pred: Tensor  # (B, A-1, fut_len, 2) neighbour futures (zeros for padded agents)


class SelfAttention(nn.Module):
    def __init__(self, cfg: MotionConfig) -> None:
        super().__init__()
        self.c_attn = nn.Linear(cfg.n_embd, 3 * cfg.n_embd)  # q, k, v for all heads
        self.c_proj = nn.Linear(cfg.n_embd, cfg.n_embd)
        self.resid_dropout = nn.Dropout(cfg.dropout)
        self.n_head = cfg.n_head

    def forward(self, x: Tensor, keep: Tensor) -> Tensor:
        B, L, C = x.shape  # keep: (B, L) bool, True where a token may be attended to
        q, k, v = self.c_attn(x).split(C, dim=2)
        q = q.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)  # (B, nh, L, hs)
        k = k.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)  # (B, nh, L, hs)
        v = v.view(B, L, self.n_head, C // self.n_head).transpose(1, 2)  # (B, nh, L, hs)
        # no dropout on the attention weights: on CPU it forces a much slower (5-10x) kernel
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=keep[:, None, None, :])
        y = y.transpose(1, 2).contiguous().view(B, L, C)  # (B, L, C): heads side by side
        return self.resid_dropout(self.c_proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: MotionConfig) -> None:
        super().__init__()
        self.c_fc = nn.Linear(cfg.n_embd, cfg.n_ff)
        self.c_proj = nn.Linear(cfg.n_ff, cfg.n_embd)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.dropout(self.c_proj(F.relu(self.c_fc(x))))


class Block(nn.Module):
    def __init__(self, cfg: MotionConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.n_embd)
        self.attn = SelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.n_embd)
        self.mlp = MLP(cfg)

    def forward(self, x: Tensor, keep: Tensor) -> Tensor:
        x = x + self.attn(self.ln_1(x), keep)
        return x + self.mlp(self.ln_2(x))


class Former(nn.Module):
    """A stack of blocks; ``layers.i`` is one layer group of the analysis."""

    def __init__(self, cfg: MotionConfig, n_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(Block(cfg) for _ in range(n_layers))

    def forward(self, x: Tensor, keep: Tensor) -> Tensor:
        for layer in self.layers:
            x = layer(x, keep)
        return x


class Decoder(nn.Module):
    """Blocks over one agent's T motion tokens, then offsets (fut_len, 2) from its last position."""

    def __init__(self, cfg: MotionConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(Block(cfg) for _ in range(cfg.n_decoder))
        self.ln_f = nn.LayerNorm(cfg.n_embd)
        self.head = nn.Linear(cfg.n_embd, 2)
        self.fut_len = cfg.fut_len

    def forward(self, x: Tensor, keep: Tensor) -> Tensor:
        for layer in self.layers:  # x: (R, T, d), keep: (R, T)
            x = layer(x, keep)
        return self.head(self.ln_f(x[:, -self.fut_len :]))  # (R, fut_len, 2)


class Embed(nn.Module):
    """Token embeddings: trajectory with time and agent-slot codes, and one projection per cue."""

    def __init__(self, cfg: MotionConfig) -> None:
        super().__init__()
        half = cfg.n_embd // 2
        self.traj = nn.Linear(4 if cfg.displacement else 2, cfg.n_embd)
        self.time = nn.Embedding(cfg.seq_len, half)  # added to channels [0, d/2)
        self.agent = nn.Embedding(cfg.max_agents, cfg.n_embd - half)  # added to channels [d/2, d)
        self.cue = nn.ModuleDict({c: nn.Linear(CUE_DIMS[c], cfg.n_embd) for c in cfg.cues})
        n_pos = {c: cfg.obs_len * (cfg.n_joints if c in POSE_CUES else 1) for c in cfg.cues}
        self.cue_pos = nn.ModuleDict({c: nn.Embedding(n_pos[c], cfg.n_embd) for c in cfg.cues})
        self.drop = nn.Dropout(cfg.dropout)

    def trajectory(self, pos: Tensor) -> Tensor:
        A, T = pos.shape[1:3]  # pos: (B, A, T, 2) or (B, A, T, 4) with displacements
        codes = torch.cat(
            [
                self.time.weight[None, :T].expand(A, T, -1),  # (A, T, d/2)
                self.agent.weight[:A, None].expand(A, T, -1),  # (A, T, d/2)
            ],
            dim=-1,
        )  # (A, T, d)
        return self.drop(self.traj(pos) + codes)  # (B, A, T, d)

    def cue_tokens(self, name: str, values: Tensor) -> Tensor:
        B, A = values.shape[:2]  # boxes: (B, A, To, 4); poses: (B, A, To, J, c), frame-major
        x = self.cue[name](values.reshape(B, A, -1, CUE_DIMS[name]))  # (B, A, Lc, d)
        return self.drop(x + self.cue_pos[name].weight)


class UnifiedMotionModel(nn.Module):
    def __init__(self, config: MotionConfig) -> None:
        super().__init__()
        self.config = config
        self.embed = Embed(config)
        self.local_former = Former(config, config.n_local)
        self.global_former = Former(config, config.n_global)
        self.plan_decoder = Decoder(config)
        self.pred_decoder = Decoder(config)
        self.apply(self._init_weights)
        n_blocks = config.n_local + config.n_global + config.n_decoder
        for name, p in self.named_parameters():  # GPT-2 style scaling of the residual projections
            if name.endswith("c_proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * n_blocks))
        for decoder in (self.plan_decoder, self.pred_decoder):  # start at the anchor (constant velocity)
            nn.init.zeros_(decoder.head.weight)

    @staticmethod
    def _init_weights(module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)
            if module.bias is not None:
                nn.init.zeros_(module.bias)
        elif isinstance(module, nn.Embedding):
            nn.init.normal_(module.weight, mean=0.0, std=0.02)

    def num_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(self, batch: MotionBatch, generator: torch.Generator | None = None) -> MotionOutput:
        """Plan for agent 0 and predict agents 1..A-1 from the observed steps of ``batch``.

        Only ``batch.traj[:, :, :obs_len]`` and the observed cues are read: the future never leaks.
        In training mode tokens are dropped at the config's mask rates, drawn from ``generator``.
        """
        cfg = self.config
        obs = batch.traj[:, :, : cfg.obs_len]  # (B, A, To, 2)
        obs_ok = batch.valid[:, :, : cfg.obs_len]  # (B, A, To)
        B, A, To, _ = obs.shape
        if cfg.max_agents < A:
            raise DataError(f"a batch holds {A} agents but the model has {cfg.max_agents} agent slots")
        agent_ok = obs_ok[:, :, -1]  # (B, A): an agent takes part iff seen at the last observed step
        anchor = self._anchor(obs, obs_ok)  # (B, A, fut_len, 2): what the decoders' offsets add to
        if self.training and cfg.mask_traj > 0:
            drop = torch.rand(B, A, To - 1, generator=generator, device=obs.device) < cfg.mask_traj
            obs_ok = obs_ok & F.pad(~drop, (0, 1), value=True)
        feats = self._features(obs, batch.valid[:, :, : cfg.obs_len])  # (B, A, To, 2 or 4)
        pos = torch.cat([feats, feats[:, :, -1:].expand(-1, -1, cfg.fut_len, -1)], dim=2)  # (B, A, T, 2|4)
        keep_traj = torch.cat([obs_ok, agent_ok[:, :, None].expand(B, A, cfg.fut_len)], dim=2)
        tokens, keep = [self.embed.trajectory(pos)], [keep_traj]  # (B, A, T, d), (B, A, T)
        for name in cfg.cues:
            values, ok = self._cue_inputs(batch, name, B, A, obs)
            tokens.append(self.embed.cue_tokens(name, values))  # (B, A, Lc, d)
            keep.append(self._cue_keep(name, ok, agent_ok, generator))  # (B, A, Lc)
        x, x_keep = torch.cat(tokens, dim=2), torch.cat(keep, dim=2)  # (B, A, L, d), (B, A, L)

        real = agent_ok.reshape(-1).nonzero().squeeze(1)  # (R,) flat indices of real agents
        h = self.local_former(x.flatten(0, 1)[real], x_keep.flatten(0, 1)[real])  # (R, L, d)
        T, d = cfg.seq_len, cfg.n_embd
        motion = h.new_zeros(B * A, T, d).index_copy(0, real, h[:, :T])  # (B*A, T, d)
        g = self.global_former(motion.view(B, A * T, d), keep_traj.reshape(B, A * T))  # (B, A*T, d)
        g = g.view(B, A, T, d)

        plan = anchor[:, 0] + self.plan_decoder(g[:, 0], keep_traj[:, 0])  # (B, fut_len, 2)
        nb = agent_ok[:, 1:].reshape(-1).nonzero().squeeze(1)  # (R',) real neighbours
        off = self.pred_decoder(g[:, 1:].flatten(0, 1)[nb], keep_traj[:, 1:].flatten(0, 1)[nb])
        off = off.new_zeros(B * (A - 1), cfg.fut_len, 2).index_copy(0, nb, off)  # (B*(A-1), fut, 2)
        ok = agent_ok[:, 1:, None, None]
        pred = (off.view(B, A - 1, cfg.fut_len, 2) + anchor[:, 1:]) * ok  # (B, A-1, fut_len, 2)
        return MotionOutput(plan, pred)

    def _features(self, obs: Tensor, obs_ok: Tensor) -> Tensor:
        """Per observed step: the position, and with ``displacement`` the step from the one before."""
        if not self.config.displacement:
            return obs
        step = (obs[:, :, 1:] - obs[:, :, :-1]) * (obs_ok[:, :, 1:] & obs_ok[:, :, :-1])[..., None]
        return torch.cat([obs, F.pad(step, (0, 0, 1, 0))], dim=-1)  # (B, A, To, 4)

    def _anchor(self, obs: Tensor, obs_ok: Tensor) -> Tensor:
        """The last position, moved on at the last observed velocity if ``velocity_anchor``."""
        cfg = self.config
        last = obs[:, :, -1, None]  # (B, A, 1, 2)
        if not cfg.velocity_anchor:
            return last.expand(-1, -1, cfg.fut_len, -1)
        seen = obs_ok[:, :, -2:].all(dim=-1)[..., None, None]  # (B, A, 1, 1): both last steps seen
        vel = (obs[:, :, -1, None] - obs[:, :, -2, None]) * seen  # (B, A, 1, 2)
        steps = torch.arange(1, cfg.fut_len + 1, dtype=obs.dtype, device=obs.device)[:, None]  # (F, 1)
        return last + vel * steps  # (B, A, fut_len, 2)

    def _cue_inputs(self, batch: MotionBatch, name: str, B: int, A: int, obs: Tensor) -> tuple[Tensor, Tensor]:
        """The cue's observed values and validity; an absent cue counts as missing everywhere."""
        cfg = self.config
        shape = (B, A, cfg.obs_len) + ((cfg.n_joints,) if name in POSE_CUES else ())
        if name not in batch.cues:
            return obs.new_zeros(*shape, CUE_DIMS[name]), torch.zeros(shape, dtype=torch.bool, device=obs.device)
        values, ok = batch.cues[name], batch.cue_valid[name]
        if tuple(ok.shape) != shape or values.shape[-1] != CUE_DIMS[name]:
            raise DataError(
                f"cue {name!r} has shape {tuple(values.shape)}, expected {(*shape, CUE_DIMS[name])}"
            )
        return values, ok

    def _cue_keep(self, name: str, ok: Tensor, agent_ok: Tensor, generator: torch.Generator | None) -> Tensor:
        """Which cue tokens may be attended to: valid, of a real agent, not dropped in training."""
        cfg = self.config
        keep = ok & agent_ok.view(*agent_ok.shape, *([1] * (ok.dim() - 2)))
        if self.training and cfg.mask_modality > 0:
            drop = torch.rand(agent_ok.shape, generator=generator, device=ok.device) < cfg.mask_modality
            keep = keep & ~drop.view(*drop.shape, *([1] * (ok.dim() - 2)))
        if self.training and name in POSE_CUES and cfg.mask_joint > 0:
            keep = keep & (torch.rand(ok.shape, generator=generator, device=ok.device) >= cfg.mask_joint)
        return keep.flatten(2)  # (B, A, Lc)


def layer_groups(cfg: MotionConfig) -> list[tuple[str, str]]:
    """The analysis's layer groups as ``[name, regex]`` pairs (first match wins), e.g. L0..L5, G0..G2."""
    groups = [("embed", r"^embed\.")]
    groups += [(f"L{i}", rf"^local_former\.layers\.{i}\.") for i in range(cfg.n_local)]
    groups += [(f"G{i}", rf"^global_former\.layers\.{i}\.") for i in range(cfg.n_global)]
    return [*groups, ("plan_decoder", r"^plan_decoder\."), ("pred_decoder", r"^pred_decoder\.")]
