"""The prediction network of the paper (III-B, III-C): context encoder + SeqMVN decoder.

Inputs are the feature dicts of :func:`riskmap.features.featurize` batched (leading axis B):
``ego`` (B, T, 6) + ``ego_mask`` (B, T); ``agents`` (B, A, T, 6) + ``agents_mask`` (B, A, T),
``agent_type`` (B, A) int codes, ``agent_size`` (B, A, 2); ``map`` (B, P, K, 2) + ``map_mask``
(B, P), ``map_type`` (B, P) int codes, ``map_attr`` (B, P, 5). Metres and m/s in the ego frame;
the modules normalise by ``POSITION_SCALE`` / ``SPEED_SCALE`` themselves. A and P are free (any
size, padding allowed); T and K are whatever the GRU / point MLP are fed (16 and 20 by default).

Encoding (:class:`ContextEncoder`):

- ego history: GRU over the T steps of [x, y, cos, sin, vx, vy] (scaled) + the step mask,
  masked steps zeroed; the last hidden state -> MLP -> the ego token.
- agent histories: the same with a type embedding and the size appended at every step.
- map polylines: a point MLP on (x, y, dx, dy) of every point + type embedding + attributes,
  max-pooled over the points -> MLP -> one token per polyline.
- tokens [ego, agents..., polylines...] go through ``layers`` pre-norm transformer blocks with a
  hand-written multi-head attention whose key mask is a finite additive float mask (-1e4), so
  padded tokens get exactly zero weight and the ego token (always valid) keeps every row finite.
  An agent is invalid when all its history steps are masked, a polyline when ``map_mask`` is
  False.

Decoding (:class:`SeqMVNDecoder`): every agent token plus a learned mode embedding -> MLP ->
T_f x (mu_x, mu_y, log_sigma_x, log_sigma_y, rho_raw) and one logit per mode; ``sigma`` =
exp(clamp(log_sigma, -4, 4)) metres; ``rho`` = 0.99 tanh(rho_raw). ``mu`` depends on the
config's ``anchor``:

- ``"cv"`` (the default): a residual on the constant-velocity extrapolation of the agent's last
  observed state, written in the agent's own heading frame (x forward, y left) and rotated into
  the ego frame: ``mu = p_last + v_last * (t - tau_last) + R(yaw_last) @ raw_mu * offset_scale``.
  An untrained decoder so starts at the constant-velocity baseline, and "brake", "turn left"
  look the same for every agent whatever its heading in the ego frame.
- ``"last"``: an offset in the ego frame from the last observed position (checkpoints saved
  before ``anchor`` existed; :func:`encoder_config_from_dict` keeps them loading as they were).

Everything in ``forward`` is exportable with the dynamo ONNX exporter (opset 18): no packed
sequences, no boolean indexing, no data-dependent Python control flow. :class:`OnnxPredictor`
wraps :class:`Predictor` with positional inputs (:data:`INPUT_KEYS`) and tuple outputs
(:data:`OUTPUT_KEYS`) for export.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor, nn

from riskmap.contract import DT
from riskmap.features import MAP_TYPES, POSITION_SCALE, SPEED_SCALE

NUM_AGENT_TYPES = 4
NUM_MAP_TYPES = len(MAP_TYPES)
SIZE_SCALE = 5.0  # m, agent length / width
MASK_VALUE = -1e4  # additive attention mask for padded keys (finite: no NaN, exp underflows to 0)
ANCHORS: tuple[str, ...] = ("cv", "last")

INPUT_KEYS: tuple[str, ...] = (
    "ego",
    "ego_mask",
    "agents",
    "agents_mask",
    "agent_type",
    "agent_size",
    "map",
    "map_mask",
    "map_type",
    "map_attr",
)
OUTPUT_KEYS: tuple[str, ...] = ("mu", "sigma", "rho", "logits", "probs", "context")


@dataclass(frozen=True)
class EncoderConfig:
    """Sizes of the encoder and decoder (defaults: 0.70 M parameters)."""

    d_model: int = 192
    # width of the history GRUs and of the per-point polyline MLP, projected to d_model by the
    # MLPs after them: they run over B x A x 16 steps and B x P x 20 points, so their width
    # sets most of the training cost on a CPU
    rnn_dim: int = 64
    point_dim: int = 64
    heads: int = 4
    layers: int = 2
    ffn_dim: int = 192
    modes: int = 6
    steps: int = 30
    dropout: float = 0.0
    type_dim: int = 16
    attr_dim: int = 5
    offset_scale: float = 10.0  # m per unit of the decoder's raw mu output
    anchor: str = "cv"  # "cv" or "last" (module docstring)

    def __post_init__(self) -> None:
        if self.d_model % self.heads:
            raise ValueError(f"d_model {self.d_model} is not a multiple of heads {self.heads}")
        if self.anchor not in ANCHORS:
            raise ValueError(f"anchor {self.anchor!r} is not one of {ANCHORS}")


def encoder_config_from_dict(data: dict[str, object]) -> EncoderConfig:
    """The :class:`EncoderConfig` of a checkpoint's ``config["model"]``.

    Checkpoints written before the ``anchor`` field decoded offsets from the last position, so
    a missing ``anchor`` means ``"last"`` (not today's default).
    """
    return EncoderConfig(**{"anchor": "last", **data})  # type: ignore[arg-type]


def _mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.ReLU(), nn.Linear(d_hidden, d_out))


def _scale_states(x: Tensor) -> Tensor:
    """[x, y, cos, sin, vx, vy] in metres and m/s -> normalised."""
    scale = x.new_tensor(
        [POSITION_SCALE, POSITION_SCALE, 1.0, 1.0, SPEED_SCALE, SPEED_SCALE],
    )
    return x / scale


def last_observed_state(states: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """The last valid step of every history and its time.

    Args:
        states: (..., T, 6) [x, y, cos, sin, vx, vy], metres, m/s (ego frame); step i at time
            (i - T + 1) * DT seconds (the last step is t = 0).
        mask: (..., T) valid steps.

    Returns:
        ``(state (..., 6), tau (...))``: the state at the last valid step and its time in
        seconds (<= 0); zeros where no step is valid.
    """
    m = mask.to(states.dtype)
    steps = torch.arange(1, m.shape[-1] + 1, dtype=states.dtype, device=states.device)
    w = m * steps
    # one-hot of the last valid step (no gather, no boolean indexing), zeros where none is
    last = (w == w.amax(dim=-1, keepdim=True)).to(states.dtype) * m
    T = states.shape[-2]
    t = (torch.arange(T, dtype=states.dtype, device=states.device) - (T - 1)) * DT
    return (states * last[..., None]).sum(dim=-2), (last * t).sum(dim=-1)


class GlobalAttentionBlock(nn.Module):
    """Pre-norm transformer block: multi-head self-attention with an additive key mask + FFN."""

    def __init__(self, d: int, heads: int, ffn_dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        self.heads = heads
        self.head_dim = d // heads
        self.norm1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.out = nn.Linear(d, d)
        self.norm2 = nn.LayerNorm(d)
        self.ffn = nn.Sequential(
            nn.Linear(d, ffn_dim), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn_dim, d)
        )
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor, key_bias: Tensor) -> Tensor:
        """x (B, N, d); key_bias (B, 1, 1, N) additive (0 valid, MASK_VALUE padded)."""
        B, N, d = x.shape
        h = self.norm1(x)
        qkv = self.qkv(h).reshape(B, N, 3, self.heads, self.head_dim).permute(2, 0, 3, 1, 4)
        q, k, v = qkv[0], qkv[1], qkv[2]  # (B, H, N, dh)
        scores = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(self.head_dim))
        attn = torch.softmax(scores + key_bias, dim=-1)
        attn = self.drop(attn)
        ctx = torch.matmul(attn, v).transpose(1, 2).reshape(B, N, d)
        x = x + self.drop(self.out(ctx))
        return x + self.drop(self.ffn(self.norm2(x)))


class ContextEncoder(nn.Module):
    """Ego / agent GRUs, polyline point MLP with max-pool, global multi-head attention.

    ``forward(batch)`` returns ``(tokens (B, 1 + A + P, d), context (B, d), valid (B, 1+A+P))``;
    ``context`` is the ego token after attention.
    """

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or EncoderConfig()
        d = cfg.d_model
        self.ego_gru = nn.GRU(6 + 1, cfg.rnn_dim, batch_first=True)
        self.ego_mlp = _mlp(cfg.rnn_dim, d, d)
        self.agent_type_emb = nn.Embedding(NUM_AGENT_TYPES, cfg.type_dim)
        self.agent_gru = nn.GRU(6 + 1 + cfg.type_dim + 2, cfg.rnn_dim, batch_first=True)
        self.agent_mlp = _mlp(cfg.rnn_dim, d, d)
        self.map_type_emb = nn.Embedding(NUM_MAP_TYPES, cfg.type_dim)
        self.point_mlp = _mlp(4 + cfg.type_dim + cfg.attr_dim, cfg.point_dim, cfg.point_dim)
        self.map_mlp = _mlp(cfg.point_dim, d, d)
        # which kind of token (ego, agent, polyline)
        self.kind_emb = nn.Parameter(torch.zeros(3, d))
        self.blocks = nn.ModuleList(
            GlobalAttentionBlock(d, cfg.heads, cfg.ffn_dim, cfg.dropout) for _ in range(cfg.layers)
        )
        self.norm = nn.LayerNorm(d)

    def _encode_ego(self, ego: Tensor, ego_mask: Tensor) -> Tensor:
        m = ego_mask.to(ego.dtype)[..., None]
        x = torch.cat((_scale_states(ego) * m, m), dim=-1)  # (B, T, 7)
        _, h = self.ego_gru(x)
        return self.ego_mlp(h[-1])  # (B, d)

    def _encode_agents(self, agents: Tensor, mask: Tensor, atype: Tensor, size: Tensor) -> Tensor:
        B, A, T, _ = agents.shape
        m = mask.to(agents.dtype)[..., None]  # (B, A, T, 1)
        emb = self.agent_type_emb(atype.clamp(0, NUM_AGENT_TYPES - 1))  # (B, A, E)
        static = torch.cat((emb, size / SIZE_SCALE), dim=-1)[:, :, None, :]  # (B, A, 1, E+2)
        static = static.expand(B, A, T, static.shape[-1]) * m
        x = torch.cat((_scale_states(agents) * m, m, static), dim=-1)
        _, h = self.agent_gru(x.reshape(B * A, T, x.shape[-1]))
        return self.agent_mlp(h[-1].reshape(B, A, -1))  # (B, A, d)

    def _encode_map(self, pts: Tensor, mtype: Tensor, attr: Tensor) -> Tensor:
        B, P, K, _ = pts.shape
        xy = pts / POSITION_SCALE
        dxy = torch.cat((torch.zeros_like(xy[:, :, :1]), xy[:, :, 1:] - xy[:, :, :-1]), dim=2)
        emb = self.map_type_emb(mtype.clamp(0, NUM_MAP_TYPES - 1))
        static = torch.cat((emb, attr), dim=-1)[:, :, None, :]
        static = static.expand(B, P, K, static.shape[-1])
        feats = self.point_mlp(torch.cat((xy, dxy * 10.0, static), dim=-1))  # (B, P, K, pd)
        return self.map_mlp(feats.amax(dim=2))  # (B, P, d)

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor, Tensor]:
        ego = self._encode_ego(batch["ego"], batch["ego_mask"])
        agents = self._encode_agents(
            batch["agents"], batch["agents_mask"], batch["agent_type"], batch["agent_size"]
        )
        polys = self._encode_map(batch["map"], batch["map_type"], batch["map_attr"])
        tokens = torch.cat(
            (
                ego[:, None, :] + self.kind_emb[0],
                agents + self.kind_emb[1],
                polys + self.kind_emb[2],
            ),
            dim=1,
        )
        agent_valid = batch["agents_mask"].to(tokens.dtype).sum(dim=-1) > 0  # (B, A)
        valid = torch.cat(
            (
                torch.ones_like(agent_valid[:, :1]),
                agent_valid,
                batch["map_mask"].to(torch.bool),
            ),
            dim=1,
        )
        key_bias = (1.0 - valid.to(tokens.dtype)) * MASK_VALUE
        key_bias = key_bias[:, None, None, :]
        for block in self.blocks:
            tokens = block(tokens, key_bias)
        tokens = self.norm(tokens)
        return tokens, tokens[:, 0], valid


class SeqMVNDecoder(nn.Module):
    """Agent tokens (B, A, d) -> SeqMVN parameters per mode and mode logits (module docstring)."""

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or EncoderConfig()
        d = cfg.d_model
        self.mode_emb = nn.Parameter(torch.randn(cfg.modes, d) * 0.5)
        self.trunk = nn.Sequential(nn.Linear(d, d), nn.ReLU())
        self.traj_head = nn.Linear(d, cfg.steps * 5)
        self.logit_head = nn.Linear(d, 1)
        if cfg.anchor == "cv":
            # start at the anchor: small residuals, sigma about 1 m, rho about 0
            with torch.no_grad():
                self.traj_head.weight.mul_(0.1)
                self.traj_head.bias.zero_()

    def forward(self, agent_tokens: Tensor, last: Tensor, tau: Tensor) -> dict[str, Tensor]:
        """SeqMVN tensors of every agent and mode.

        Args:
            agent_tokens: (B, A, d).
            last: (B, A, 6) [x, y, cos, sin, vx, vy] of the last observed step, metres, m/s
                (ego frame).
            tau: (B, A) time of that step, s (<= 0).

        Returns:
            ``mu`` / ``sigma`` (B, A, M, T_f, 2) metres (ego frame), ``rho`` (B, A, M, T_f),
            ``logits`` / ``probs`` (B, A, M).
        """
        B, A, _ = agent_tokens.shape
        M, T = self.cfg.modes, self.cfg.steps
        h = self.trunk(agent_tokens[:, :, None, :] + self.mode_emb)  # (B, A, M, d)
        raw = self.traj_head(h).reshape(B, A, M, T, 5)
        logits = self.logit_head(h)[..., 0]  # (B, A, M)
        off = raw[..., 0:2] * self.cfg.offset_scale  # (B, A, M, T, 2)
        xy = last[:, :, None, None, 0:2]
        if self.cfg.anchor == "last":
            mu = off + xy
        else:
            t = torch.arange(1, T + 1, dtype=raw.dtype, device=raw.device) * DT  # (T,)
            horizon = t - tau[:, :, None]  # (B, A, T) seconds since the last observation
            cv = last[:, :, None, 4:6] * horizon[..., None]  # (B, A, T, 2)
            c, s = last[:, :, None, None, 2], last[:, :, None, None, 3]
            rot = torch.stack(
                (c * off[..., 0] - s * off[..., 1], s * off[..., 0] + c * off[..., 1]), dim=-1
            )
            mu = xy + cv[:, :, None] + rot
        sigma = torch.exp(torch.clamp(raw[..., 2:4], -4.0, 4.0))
        rho = 0.99 * torch.tanh(raw[..., 4])
        return {
            "mu": mu,
            "sigma": sigma,
            "rho": rho,
            "logits": logits,
            "probs": torch.softmax(logits, dim=-1),
        }


class Predictor(nn.Module):
    """Encoder + decoder: ``forward(batch) -> {mu, sigma, rho, logits, probs, context}``.

    Shapes: ``mu`` / ``sigma`` (B, A, M, T_f, 2) metres (ego frame), ``rho`` (B, A, M, T_f),
    ``logits`` / ``probs`` (B, A, M), ``context`` (B, d). Padded agents get finite, meaningless
    outputs; mask them with ``agents_mask.any(-1)``.
    """

    def __init__(self, cfg: EncoderConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or EncoderConfig()
        self.encoder = ContextEncoder(cfg)
        self.decoder = SeqMVNDecoder(cfg)

    def forward(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        tokens, context, _ = self.encoder(batch)
        A = batch["agents"].shape[1]
        last, tau = last_observed_state(batch["agents"], batch["agents_mask"])
        out = self.decoder(tokens[:, 1 : 1 + A], last, tau)
        out["context"] = context
        return out


class OnnxPredictor(nn.Module):
    """:class:`Predictor` with positional inputs (:data:`INPUT_KEYS`) and tuple outputs
    (:data:`OUTPUT_KEYS`), the form the ONNX exporter and the service use."""

    def __init__(self, predictor: Predictor) -> None:
        super().__init__()
        self.predictor = predictor

    def forward(
        self,
        ego: Tensor,
        ego_mask: Tensor,
        agents: Tensor,
        agents_mask: Tensor,
        agent_type: Tensor,
        agent_size: Tensor,
        map: Tensor,  # the feature name (shadows the builtin)
        map_mask: Tensor,
        map_type: Tensor,
        map_attr: Tensor,
    ) -> tuple[Tensor, ...]:
        inputs = (ego, ego_mask, agents, agents_mask, agent_type, agent_size)
        inputs += (map, map_mask, map_type, map_attr)
        out = self.predictor(dict(zip(INPUT_KEYS, inputs, strict=True)))
        return tuple(out[k] for k in OUTPUT_KEYS)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)
