"""Sessions that learn (issue 34): a session's executed steps as observations, the warm-started
re-estimate of kd, kb with its uncertainty, informative (exploring) actions, and the hold /
reached decision. Pure functions: the session service (backend.services.planning) and the
bench (bench.planning_learning) call them the same way.

Uncertainties are 1-sigma of log(kb/kd) (dimensionless: 0.1 is about +-10 % on the ratio).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from models.shapes import MAX_DISPLACEMENT, MAX_ROTATION, N_EDGES
from workers.planning.estimation import (
    R_MAX,
    R_MIN,
    Observation,
    curvature_sigma,
    estimate_params,
    split_ratio,
)
from workers.planning.model import Model, is_differentiable

LEARN_STARTS = 3  # gradient starts of a warm-started re-estimate (around the last ratio)
LEARN_STEPS = 30  # Adam steps of a warm-started re-estimate
PERCEPTION_NOISE_M = 0.001  # the loss rise that the curvature uncertainty is measured at, m
MIN_SIGMA = 0.05  # the hypotheses never lie closer than this (log r) to the estimate
EXPLORE_SLACK_M = 0.005  # an exploring action may take the shape this much further from the target


@dataclass(frozen=True)
class SessionEstimate:
    """The parameters a step planned with: kd N*s/m, kb N*m/rad, ratio kb/kd, its 1-sigma
    uncertainty in log r (inf: nothing observed yet), how many observations it is from, the
    mean node distance m at the estimate (None before any), and where it comes from."""

    kd: float
    kb: float
    ratio: float
    ratio_uncertainty: float
    n_observations: int
    loss: float | None
    source: str  # "mid" | "given" | "estimated" | "learned"

    def as_dict(self) -> dict[str, Any]:
        """JSON-able (an infinite uncertainty as None)."""
        out = asdict(self)
        if not math.isfinite(self.ratio_uncertainty):
            out["ratio_uncertainty"] = None
        return out

    @staticmethod
    def initial(kd: float, kb: float, source: str, sigma: float | None = None) -> SessionEstimate:
        """The estimate before the session's own observations (sigma None: unknown)."""
        s = math.inf if sigma is None or not math.isfinite(sigma) else float(sigma)
        return SessionEstimate(float(kd), float(kb), float(kb) / float(kd), s, 0, None, source)

    @staticmethod
    def from_dict(d: dict[str, Any]) -> SessionEstimate:
        """Inverse of as_dict."""
        s = d.get("ratio_uncertainty")
        return SessionEstimate(
            float(d["kd"]),
            float(d["kb"]),
            float(d["ratio"]),
            math.inf if s is None else float(s),
            int(d.get("n_observations", 0)),
            None if d.get("loss") is None else float(d["loss"]),
            str(d.get("source", "learned")),
        )


def motion_of(action: dict[str, Any]) -> np.ndarray:
    """An action dict -> (3,) [dx m, dy m, dtheta rad]."""
    return np.array([action["dx"], action["dy"], action["dtheta"]], dtype=np.float64)


def step_observations(
    steps: Sequence[tuple[Any, dict[str, Any] | None]],
) -> list[Observation]:
    """[(observed (16, 2) m, executed action or None), ...] in step order -> the observations
    (before, edge, motion, after): step j's executed action is the one that ran between step
    j - 1's shape and step j's (None: nothing ran, no observation)."""
    out: list[Observation] = []
    for j in range(1, len(steps)):
        a = steps[j][1]
        if a is None:
            continue
        before = np.asarray(steps[j - 1][0], dtype=np.float64)
        after = np.asarray(steps[j][0], dtype=np.float64)
        out.append((before, int(a["edge"]), motion_of(a), after))
    return out


def learn(
    observations: Sequence[Observation],
    *,
    length: float,
    mass: float,
    model: Model,
    previous: SessionEstimate,
    seed: int = 0,
) -> SessionEstimate:
    """Re-estimate kd, kb from all the observations (the batched gradient estimate, warm-started
    at the previous ratio) -> SessionEstimate. Its uncertainty: the bootstrap over observations
    (3 or more), else the loss curvature (the log r half-width where the profile rises by 1 mm);
    `previous` unchanged when there is nothing to learn from (or the estimate is not finite)."""
    if not observations:
        return previous
    est = estimate_params(
        observations,
        length=length,
        mass=mass,
        model=model,
        method="gradient",
        starts=LEARN_STARTS,
        steps=LEARN_STEPS,
        seed=seed,
        init_ratio=previous.ratio,
    )
    if not all(math.isfinite(v) for v in (est.kd, est.kb, est.ratio, est.loss)):
        return previous  # (observations the model cannot explain at all: nothing learned)
    sigma = est.ratio_uncertainty
    if len(observations) < 3 or not math.isfinite(sigma):
        logr = np.log([p[0] for p in est.profile])
        sigma = curvature_sigma(logr, np.array([p[1] for p in est.profile]), PERCEPTION_NOISE_M)
    return SessionEstimate(
        kd=est.kd,
        kb=est.kb,
        ratio=est.ratio,
        ratio_uncertainty=float(sigma),
        n_observations=len(observations),
        loss=est.loss,
        source="learned",
    )


def hypotheses(est: SessionEstimate, n: int = 5) -> np.ndarray:
    """(n,) kb/kd hypotheses to tell apart: spread over the whole range before any observation
    or with an unknown uncertainty, else est.ratio * exp(+-2 sigma) (sigma >= MIN_SIGMA)."""
    if est.n_observations == 0 or not math.isfinite(est.ratio_uncertainty):
        return np.exp(np.linspace(math.log(R_MIN), math.log(R_MAX), n))
    s = max(float(est.ratio_uncertainty), MIN_SIGMA)
    g = math.log(est.ratio) + np.linspace(-2 * s, 2 * s, n)
    return np.exp(np.clip(g, math.log(R_MIN), math.log(R_MAX)))


def candidate_actions(n_per_edge: int, rng: np.random.Generator) -> np.ndarray:
    """(15 * n_per_edge, 4) [edge, dx m, dy m, dtheta rad] valid candidates: every edge, moves of
    5-10 cm in any direction, turns within +-pi/4."""
    E = np.repeat(np.arange(N_EDGES), n_per_edge)
    d = rng.uniform(0.5 * MAX_DISPLACEMENT, MAX_DISPLACEMENT, len(E))
    phi = rng.uniform(-math.pi, math.pi, len(E))
    th = rng.uniform(-MAX_ROTATION, MAX_ROTATION, len(E))
    return np.stack([E, d * np.cos(phi), d * np.sin(phi), th], axis=1)


def informative_action(
    shape: Any,
    ratios: np.ndarray,
    *,
    length: float,
    mass: float,
    model: Model,
    n_per_edge: int = 8,
    seed: int = 0,
    target: Any = None,
    slack: float = math.inf,
) -> tuple[dict[str, Any], float]:
    """(16, 2) m shape and H kb/kd hypotheses -> (the candidate action whose predicted results
    under the hypotheses disagree most, that disagreement: mean over nodes of the spread (std)
    of the predicted node positions across the hypotheses, m). Not random: the candidates are
    drawn, the choice is the most telling one. With a (16, 2) m target, only candidates whose
    mean predicted result is at most `slack` m further from it than the shape is now compete
    (all of them when none is)."""
    S = np.asarray(shape, dtype=np.float64)
    cand = candidate_actions(n_per_edge, np.random.default_rng(seed))
    C, H = len(cand), len(ratios)
    dtype = torch.float32 if is_differentiable(model) else torch.float64
    kdkb = np.array([split_ratio(float(r)) for r in ratios])  # (H, 2)
    params = np.concatenate([np.repeat(kdkb, C, axis=0), np.tile([[length, mass]], (H * C, 1))], 1)
    with torch.no_grad():
        pred = model(
            torch.as_tensor(S, dtype=dtype)[None].expand(H * C, -1, -1).contiguous(),
            torch.as_tensor(np.tile(cand[:, 0], H), dtype=torch.long),
            torch.as_tensor(np.tile(cand[:, 1:], (H, 1)), dtype=dtype),
            torch.as_tensor(params, dtype=dtype),
        )
    P = pred.detach().double().reshape(H, C, -1, 2)
    spread = (P - P.mean(0, keepdim=True)).pow(2).sum(-1).mean(0).sqrt().mean(-1)  # (C,) m
    score = spread.clone()
    if target is not None and math.isfinite(slack):
        T = torch.as_tensor(np.asarray(target, dtype=np.float64))
        now = float((torch.as_tensor(S) - T).norm(dim=-1).mean())
        worse = (P.mean(0) - T).norm(dim=-1).mean(-1) > now + slack  # (C,)
        if not bool(worse.all()):
            score[worse] = -1.0
    k = int(score.argmax())
    a = cand[k]
    action = {"edge": int(a[0]), "dx": float(a[1]), "dy": float(a[2]), "dtheta": float(a[3])}
    return action, float(spread[k])


def hold_or_act(
    error: float, expected: float, *, tolerance: float, margin: float
) -> tuple[str | None, str]:
    """Observed error m and the planned action's expected error m -> (hold reason or None, the
    session's status "reached" | "active"). Reached: error under the tolerance (no action);
    held: the action is not predicted to lower the error by at least the margin."""
    if error < tolerance:
        return (
            f"reached: error {error * 1000:.2f} mm is under the tolerance "
            f"{tolerance * 1000:.2f} mm",
            "reached",
        )
    if expected > error - margin:
        return (
            f"hold: no action is predicted to lower the error by {margin * 1000:.2f} mm "
            f"(best predicted {expected * 1000:.2f} mm from {error * 1000:.2f} mm)",
            "active",
        )
    return None, "active"


@dataclass(frozen=True)
class NextStep:
    """What a session does after an observation: the action (None: hold or reached), its
    predicted shape (16, 2) m and error to the target m, the mode ("explore" | "target" | "hold"
    | "reached"), the session's status, why it holds, and an exploring action's disagreement m."""

    action: dict[str, Any] | None
    predicted: np.ndarray | None
    predicted_error: float | None
    mode: str
    status: str
    hold_reason: str | None = None
    disagreement: float | None = None


def plan_next(
    observed: Any,
    target: Any,
    est: SessionEstimate,
    *,
    index: int,
    length: float,
    mass: float,
    model: Model,
    explore: int = 0,
    tolerance: float = 0.005,
    margin: float = 0.0005,
    horizon: int = 1,
    explore_slack: float = EXPLORE_SLACK_M,
) -> NextStep:
    """A session's step `index` from its observed (16, 2) m shape with the estimate `est`: an
    informative action while index < explore (and the error above the tolerance; among those
    predicted to take it at most `explore_slack` m further from the target), else the best
    action toward the target (seeded by index), or none when the error is under the tolerance
    or no action is predicted to lower it by `margin` m."""
    from models.shapes import shape_error
    from workers.planning.actions import best_action

    S, T = np.asarray(observed, dtype=np.float64), np.asarray(target, dtype=np.float64)
    error = float(shape_error(S, T))
    params = np.array([est.kd, est.kb, length, mass])
    if index < explore and error >= tolerance:
        action, spread = informative_action(
            S,
            hypotheses(est),
            length=length,
            mass=mass,
            model=model,
            seed=index,
            target=T,
            slack=explore_slack,
        )
        dtype = torch.float32 if is_differentiable(model) else torch.float64
        with torch.no_grad():
            pred = model(
                torch.as_tensor(S, dtype=dtype)[None],
                torch.tensor([action["edge"]]),
                torch.as_tensor(motion_of(action), dtype=dtype)[None],
                torch.as_tensor(params, dtype=dtype)[None],
            )
        P = pred[0].detach().double().numpy()
        return NextStep(
            action, P, float(shape_error(P, T)), "explore", "active", disagreement=spread
        )
    ba = best_action(S, T, params, model=model, horizon=horizon, seed=index)
    expected = ba.predicted_error if ba.horizon == 1 else ba.sequence_error
    reason, status = hold_or_act(error, float(expected), tolerance=tolerance, margin=margin)
    P = np.asarray(ba.predicted, dtype=np.float64)
    if reason is not None:
        mode = "reached" if status == "reached" else "hold"
        return NextStep(None, P, float(ba.predicted_error), mode, status, hold_reason=reason)
    return NextStep(ba.action, P, float(ba.predicted_error), "target", status)
