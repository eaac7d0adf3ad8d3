"""Stage 2 (paper III-D to III-F): risk-parameter heads, the cost in torch, the imitation losses.

:class:`RiskHeads` maps the stage-1 context feature (B, D) and the ego's situation (B, F) (the
features of :mod:`riskmap.situation`: speed, speed limit, acceleration, the gap to a lead and its
speed, the gap to a binding stop line, the speed the curve ahead allows) to the cost parameters of
:class:`riskmap.cost.CostParams`: ``beta`` and ``lam`` (B, 3, 30) per distance channel (reference
lane, static obstacle, traffic light), ``w_col`` (B, 30), ``w_smooth`` (B, 2), ``w_d`` (B,) and the
target speed ``v_bar`` (B, 30) from a shallow decoder. ``time_varying=False`` gives one value per
channel broadcast over the 30 steps (the paper's "constant" rows); ``form="linear"`` is the LN
ablation (``beta * d + lam``). At initialisation every head outputs the hand-set parameters
(``riskmap.cost.default_params``) and ``v_bar`` = :meth:`RiskHeads.speed_prior` (from the current
speed towards what the road ahead allows; the current speed for heads of the old two state
features), so training starts from the hand-set planner with a target speed that moves.

:func:`torch_cost` is :func:`riskmap.cost.evaluate_cost` in torch, term for term (a parity test
holds them within 1e-5 relative). :func:`imitation_losses` are the paper's terms: the demo's cost,
``L_sel = CE(softmin(C_samples), softmin(||S - T_demo||))``, ``L_l2`` (the nearest sample's cost
against the demo's), ``L_con = 1 / Var(C)``, ``L_v``; each can be switched off.

Measurement layout (:data:`model_export.cost_measure.MEAS_KEYS`): (..., 30, 7)
[d_ref, d_sdf, d_tl, p_col, accel, yaw_rate, speed].
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn
from torch.nn import functional

from riskmap.cost import EXP_CLAMP, default_params
from riskmap.situation import HEAD_STATE_FEATURES, HEAD_STATE_SCALE, check_state_features

STEPS = 30
# the target-speed prior of the situation features (RiskHeads.speed_prior): how a driver pulls
# away and slows down, m/s^2, and the gap left before a stop line or a lead, m
PRIOR_ACCEL = 2.0
PRIOR_DECEL = 3.0
PRIOR_GAP_M = 2.0
LOSS_TERMS = ("demo", "sel", "l2", "con", "v")


def _inv_softplus(x: float) -> float:
    return math.log(math.expm1(x))


def _logit(p: float) -> float:
    return math.log(p / (1.0 - p))


# risk form: lambda per channel [reference lane, static obstacle, traffic light] has a fixed sign
# (risk grows away from the lane, towards obstacles and stop lines) and a bounded magnitude
# (1/m), so exp(lambda * d) cannot run away over the measured range of d
LAM_SIGN = (1.0, -1.0, -1.0)
LAM_MAX = (3.0, 6.0, 3.0)


@dataclass(frozen=True)
class HeadConfig:
    """Architecture of the risk heads and the form of the cost."""

    context_dim: int = 192
    hidden: int = 128
    time_varying: bool = True
    form: str = "risk"  # "risk" (beta * exp(lambda * d)) or "linear" (beta * d + lambda)
    # the ``state`` input: names of riskmap.situation.HEAD_STATE_FEATURES, "speed" first
    state_features: tuple[str, ...] = HEAD_STATE_FEATURES
    # the least weight of the speed term: imitation of drivers who mostly keep their speed
    # drove w_d to ~0, and a planner without it never pulls away (the smoothness term wins)
    w_d_floor: float = 0.0
    # False: v_bar is the situation's speed prior itself (RiskHeads.speed_prior), not a learnt
    # residual of it (see docs/model.md: the demonstrations' speeds mix what a driver wants with
    # yielding that the features do not show, and a target regressed on them stays put)
    learn_v_bar: bool = True

    def __post_init__(self) -> None:
        if self.form not in ("risk", "linear"):
            raise ValueError(f"form must be 'risk' or 'linear', not {self.form!r}")
        object.__setattr__(self, "state_features", check_state_features(self.state_features))


class RiskHeads(nn.Module):
    """Cost parameters from the context feature (module docstring)."""

    def __init__(self, cfg: HeadConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or HeadConfig()
        n = STEPS if cfg.time_varying else 1
        self.n = n
        self.trunk = nn.Sequential(
            nn.Linear(cfg.context_dim + len(cfg.state_features), cfg.hidden), nn.ReLU(),
            nn.Linear(cfg.hidden, cfg.hidden), nn.ReLU(),
        )  # fmt: skip
        # one linear layer per group; zero weights + bias = the hand-set values at init
        self.beta = nn.Linear(cfg.hidden, 3 * n)
        self.lam = nn.Linear(cfg.hidden, 3 * n)
        self.w_col = nn.Linear(cfg.hidden, n)
        self.w_smooth = nn.Linear(cfg.hidden, 2)
        self.w_d = nn.Linear(cfg.hidden, 1)
        self.v_bar = nn.Sequential(nn.Linear(cfg.hidden, 64), nn.ReLU(), nn.Linear(64, STEPS))
        scales = [HEAD_STATE_SCALE[f] for f in cfg.state_features]
        self.register_buffer("state_scale", torch.tensor(scales, dtype=torch.float32), False)
        d = default_params()
        if cfg.form == "linear":  # start flat: risk = 0 * d + 0 (the data decides)
            beta0, lam0 = [0.1, -0.1, -0.1], [0.0, 0.0, 0.0]
        else:
            beta0, lam0 = d.beta.tolist(), d.lam.tolist()
        if cfg.form == "risk":  # lambda = sign * max * sigmoid(raw): monotone, bounded risk
            lam_raw = [_logit(abs(x) / m) for x, m in zip(lam0, LAM_MAX, strict=True)]
        else:
            lam_raw = lam0
        init = {
            self.beta: [_inv_softplus(b) for b in beta0] if cfg.form == "risk" else beta0,
            self.lam: lam_raw,
            self.w_col: [_inv_softplus(float(d.w_col))],
            self.w_smooth: [_inv_softplus(w) for w in d.w_smooth.tolist()],
            self.w_d: [_inv_softplus(max(d.w_d - cfg.w_d_floor, 1e-3))],
        }
        for layer, values in init.items():
            nn.init.zeros_(layer.weight)
            per = torch.tensor(values, dtype=torch.float32)
            reps = layer.out_features // per.numel()
            layer.bias.data = per.repeat_interleave(reps)
        nn.init.zeros_(self.v_bar[-1].weight)
        nn.init.zeros_(self.v_bar[-1].bias)

    def forward(self, context: Tensor, state: Tensor) -> dict[str, Tensor]:
        """``context`` (B, D), ``state`` (B, F) (``cfg.state_features``, unscaled; speed
        first, m/s) -> parameters.

        Returns ``beta`` / ``lam`` (B, 3, 30), ``w_col`` (B, 30), ``w_smooth`` (B, 2),
        ``w_d`` (B,), ``v_bar`` (B, 30) m/s.
        """
        B = context.shape[0]
        x = torch.cat((context, state / self.state_scale), dim=-1)
        h = self.trunk(x)
        beta = self.beta(h).reshape(B, 3, self.n)
        if self.cfg.form == "risk":
            beta = functional.softplus(beta)
        lam = self.lam(h).reshape(B, 3, self.n)
        if self.cfg.form == "risk":
            lam = (
                torch.tensor(LAM_SIGN)[:, None]
                * torch.tensor(LAM_MAX)[:, None]
                * torch.sigmoid(lam)
            )
        w_col = functional.softplus(self.w_col(h)).reshape(B, self.n)
        return {
            "beta": beta.expand(B, 3, STEPS),
            "lam": lam.expand(B, 3, STEPS),
            "w_col": w_col.expand(B, STEPS),
            "w_smooth": functional.softplus(self.w_smooth(h)),
            "w_d": self.cfg.w_d_floor + functional.softplus(self.w_d(h))[:, 0],
            "v_bar": functional.softplus(
                self.speed_prior(state) + self.v_bar(h)
                if self.cfg.learn_v_bar
                else self.speed_prior(state)
            ),
        }

    def speed_prior(self, state: Tensor) -> Tensor:
        """(B, F) state -> (B, 30) m/s: the target speed the learnt ``v_bar`` is a residual of.

        With the situation features: from the current speed towards the road's speed (the limit,
        or less where the curve ahead allows less; less again where a binding stop line or a
        lead leaves room only for a stop at ``PRIOR_DECEL`` short of ``PRIOR_GAP_M``), at most
        ``PRIOR_ACCEL`` up and ``PRIOR_DECEL`` down per second. Heads of the old two features
        keep the current speed (their former prior)."""
        names = self.cfg.state_features
        v0 = state[:, :1]
        if not {"speed_limit", "curve_speed", "stop_gap", "lead_gap", "lead_speed"} <= set(names):
            return v0.expand(-1, STEPS)
        col = {n: state[:, names.index(n)][:, None] for n in names}
        room_stop = (col["stop_gap"] - PRIOR_GAP_M).clamp_min(0.0)
        room_lead = (col["lead_gap"] - PRIOR_GAP_M).clamp_min(0.0)
        v_stop = torch.sqrt(2.0 * PRIOR_DECEL * room_stop)
        v_lead = torch.sqrt(2.0 * PRIOR_DECEL * room_lead) + col["lead_speed"].clamp_min(0.0)
        target = torch.minimum(torch.minimum(col["speed_limit"], col["curve_speed"]), v_stop)
        target = torch.minimum(target, v_lead)
        t = torch.arange(1, STEPS + 1, dtype=state.dtype) * 0.1
        change = torch.minimum(torch.maximum(target - v0, -PRIOR_DECEL * t), PRIOR_ACCEL * t)
        return v0 + change


def torch_cost(meas: Tensor, params: dict[str, Tensor], form: str = "risk") -> dict[str, Tensor]:
    """:func:`riskmap.cost.evaluate_cost` in torch.

    Args:
        meas: (B, S, 30, 7) measurements (module docstring).
        params: :class:`RiskHeads` outputs (``v_bar`` the target speed per step).

    Returns:
        ``cost``, ``risk``, ``smooth``, ``speed`` (B, S); ``components`` (B, S, 4).
    """
    d = meas[..., 0:3]  # (B, S, T, 3)
    beta = params["beta"].transpose(1, 2)[:, None]  # (B, 1, T, 3)
    lam = params["lam"].transpose(1, 2)[:, None]
    if form == "linear":
        ch = beta * d + lam
    else:
        ch = beta * torch.exp(torch.clamp(lam * d, max=EXP_CLAMP))
    col = params["w_col"][:, None, :] * meas[..., 3]
    channel = torch.cat((ch, col[..., None]), dim=-1)  # (B, S, T, 4)
    risk = channel.sum(-1).mean(-1)
    w = params["w_smooth"]
    smooth = w[:, 0:1] * (meas[..., 4] ** 2).mean(-1) + w[:, 1:2] * (meas[..., 5] ** 2).mean(-1)
    speed = params["w_d"][:, None] * (params["v_bar"][:, None, :] - meas[..., 6]).abs().mean(-1)
    return {
        "cost": risk + smooth + speed,
        "risk": risk,
        "smooth": smooth,
        "speed": speed,
        "components": channel.mean(2),
    }


@dataclass(frozen=True)
class LossConfig:
    """Which imitation terms are on, their weights and the softmin temperatures."""

    terms: tuple[str, ...] = LOSS_TERMS
    weights: dict[str, float] = field(default_factory=lambda: dict.fromkeys(LOSS_TERMS, 1.0))
    distance_temperature_m: float = 1.0
    cost_temperature: float = 1.0
    # v_bar learnt by L_v alone (the cost sees it without a gradient): a regression of the
    # demonstrations' speeds on the situation, not a knob the selection terms turn to make
    # every speed equally cheap
    v_bar_regression_only: bool = False

    def __post_init__(self) -> None:
        unknown = set(self.terms) - set(LOSS_TERMS)
        if unknown:
            raise ValueError(f"unknown loss terms {sorted(unknown)}; known: {LOSS_TERMS}")


def sample_distance(xy: Tensor, demo_xy: Tensor) -> Tensor:
    """Mean L2 distance over the 30 steps of every sample (B, S, 30, 2) to the demo (B, 30, 2)."""
    return torch.linalg.vector_norm(xy - demo_xy[:, None], dim=-1).mean(-1)


def imitation_losses(
    cost: Tensor,
    demo_cost: Tensor,
    distance: Tensor,
    valid: Tensor,
    v_bar: Tensor,
    demo_speed: Tensor,
    cfg: LossConfig | None = None,
) -> dict[str, Tensor]:
    """The paper's stage-2 losses, averaged over the batch.

    Args:
        cost: (B, S) sample costs; ``demo_cost`` (B,) the demonstration's cost.
        distance: (B, S) mean distance of each sample to the demo, m.
        valid: (B, S) bool, selectable samples (every row must have one).
        v_bar: (B, 30) target speeds; ``demo_speed`` (B, 30) m/s.

    Returns:
        ``loss`` (the weighted sum of the switched-on terms) and every term (even when off).
    """
    cfg = cfg or LossConfig()
    big = torch.finfo(cost.dtype).max / 4
    c_masked = torch.where(valid, cost, big)
    log_p = functional.log_softmax(-c_masked / cfg.cost_temperature, dim=-1)
    d_masked = torch.where(valid, distance, big)
    q = functional.softmax(-d_masked / cfg.distance_temperature_m, dim=-1)
    sel = -(q * torch.where(valid, log_p, 0.0)).sum(-1)
    nearest = torch.argmin(d_masked, dim=-1)
    c_near = torch.gather(cost, 1, nearest[:, None])[:, 0]
    # cost regression, Huber (quadratic within 1 of the demo's cost, linear beyond): the
    # exponential risk makes a squared error of far-off costs explode
    l2 = functional.smooth_l1_loss(c_near, demo_cost, reduction="none", beta=1.0)
    n = valid.sum(-1).clamp_min(1)
    mean = (cost * valid).sum(-1) / n
    var = (((cost - mean[:, None]) ** 2) * valid).sum(-1) / n
    con = 1.0 / (var + 1e-3)
    lv = ((v_bar - demo_speed) ** 2).mean(-1)
    terms = {"demo": demo_cost, "sel": sel, "l2": l2, "con": con, "v": lv}
    out = {k: v.mean() for k, v in terms.items()}
    out["loss"] = sum(cfg.weights.get(k, 1.0) * out[k] for k in cfg.terms)
    return out
