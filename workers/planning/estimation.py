"""Physical-parameter estimation from observed actions (D5.5 section 3.4.1).

Two methods: "grid" (forward passes over a grid of log(kb/kd), refined once) and "gradient"
(Adam through a differentiable model on sigmoid-bounded kd, kb; several starts and every
observation in one batch). On this overdamped rope only the ratio r = kb/kd is identifiable, so
both methods estimate r and then apply one split rule (`split_ratio`):

    kd = clip(sqrt(kd_min * kd_max), kb_min / r, kb_max / r),  kb = r * kd

i.e. kd at the geometric middle of its range, moved only as far as needed for kb to stay inside
its range. The uncertainty of r is a bootstrap over observations of the per-observation loss
profile over log r (cheap: the profile is computed once).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import torch

from models.shapes import KB_RANGE, KD_RANGE, N_EDGES, N_NODES
from workers.planning.model import Model, is_differentiable

R_MIN = KB_RANGE[0] / KD_RANGE[1]
R_MAX = KB_RANGE[1] / KD_RANGE[0]

Observation = tuple[np.ndarray, int, np.ndarray, np.ndarray]
FIT_SLACK = 0.005  # a seen shape up to this much longer than its rope is taken as it is


@dataclass(frozen=True)
class Estimate:
    """Estimated kd N*s/m, kb N*m/rad, ratio kb/kd and its relative (1-sigma, log) uncertainty."""

    kd: float
    kb: float
    ratio: float
    ratio_uncertainty: float
    loss: float  # mean node distance m at the estimate
    loss_curve: list[float]
    method: str
    seconds: float
    split_rule: str = "kd = clip(sqrt(kd_min*kd_max), kb_min/r, kb_max/r); kb = r*kd"
    ratio_interval: tuple[float, float] = (math.nan, math.nan)  # bootstrap 5 %..95 %
    profile: list[tuple[float, float]] = field(default_factory=list)  # (ratio, loss m)

    def as_dict(self) -> dict:
        """JSON-able dict."""
        return {
            "kd": self.kd,
            "kb": self.kb,
            "ratio": self.ratio,
            "ratio_uncertainty": self.ratio_uncertainty,
            "ratio_interval": list(self.ratio_interval),
            "loss": self.loss,
            "loss_curve": self.loss_curve,
            "method": self.method,
            "seconds": self.seconds,
            "split_rule": self.split_rule,
            "profile": [list(p) for p in self.profile],
        }


def split_ratio(ratio: float) -> tuple[float, float]:
    """kb/kd -> (kd, kb) by the split rule, both inside their ranges."""
    r = float(np.clip(ratio, R_MIN, R_MAX))
    kd = math.sqrt(KD_RANGE[0] * KD_RANGE[1])
    kd = float(np.clip(kd, KB_RANGE[0] / r, KB_RANGE[1] / r))
    kd = float(np.clip(kd, *KD_RANGE))
    return kd, float(np.clip(r * kd, *KB_RANGE))


def fit_length(shape: np.ndarray, length: float) -> np.ndarray:
    """A seen (16, 2) m shape -> (16, 2) m: its middle stretch of arc length `length`, resampled
    to 16 nodes by arc length; unchanged when it is at most FIT_SLACK longer. Why: the line
    graph of a mask reaches into the DLO's round end caps, so a seen DLO is 2-4 % longer than
    it is and its nodes sit outward along it; the model's nodes are the DLO's own (fitted, the
    kb/kd error of the `apart` rope's 2-observation estimates: median 11 % -> 5 %)."""
    S = np.asarray(shape, dtype=np.float64)
    seg = np.linalg.norm(np.diff(S, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    total = float(cum[-1])
    if not (np.isfinite(total) and total > float(length) * (1 + FIT_SLACK)):
        return S
    cut = 0.5 * (total - float(length))
    u = np.linspace(cut, total - cut, N_NODES)
    return np.stack([np.interp(u, cum, S[:, k]) for k in (0, 1)], axis=1)


def _stack(
    observations: Sequence[Observation], length: float, mass: float, dtype, *, fit: bool = True
):
    """Observations -> batched tensors (O,16,2), (O,), (O,3), (O,16,2); with `fit` both shapes
    fitted to `length` (`fit_length`)."""
    if len(observations) == 0:
        raise ValueError("observations: need at least one")
    init, edges, mot, fin = [], [], [], []
    for i, ob in enumerate(observations):
        try:
            a, e, m, f = ob
        except (TypeError, ValueError) as exc:
            raise ValueError(f"observations[{i}]: expected (initial, edge, motion, final)") from exc
        a = np.asarray(a, dtype=np.float64)
        f = np.asarray(f, dtype=np.float64)
        m = np.asarray(m, dtype=np.float64).reshape(-1)
        if a.shape != (N_NODES, 2) or f.shape != (N_NODES, 2) or m.shape != (3,):
            raise ValueError(f"observations[{i}]: shapes must be (16, 2) and motion (3,)")
        if not (0 <= int(e) <= N_EDGES - 1):
            raise ValueError(f"observations[{i}]: edge {e} outside [0, 14]")
        if fit and 0.15 <= length <= 0.50:
            a, f = fit_length(a, length), fit_length(f, length)
        init.append(a)
        edges.append(int(e))
        mot.append(m)
        fin.append(f)
    if not (0.15 <= length <= 0.50):
        raise ValueError(f"length: {length} outside [0.15, 0.50] m")
    if not (0.01 <= mass <= 0.10):
        raise ValueError(f"mass: {mass} outside [0.01, 0.10] kg")
    t = lambda x: torch.as_tensor(np.stack(x), dtype=dtype)  # noqa: E731
    return t(init), torch.as_tensor(edges, dtype=torch.long), t(mot), t(fin)


def _per_obs_loss(model: Model, ratios: np.ndarray, obs, length: float, mass: float) -> np.ndarray:
    """Mean node distance (G, O) m of every observation at every ratio (split rule applied)."""
    init, edges, mot, fin = obs
    G, n_obs = len(ratios), init.shape[0]
    kdkb = np.array([split_ratio(r) for r in ratios])
    params = torch.as_tensor(
        np.concatenate(
            [np.repeat(kdkb, n_obs, axis=0), np.tile([[length, mass]], (G * n_obs, 1))], axis=1
        ),
        dtype=init.dtype,
    )
    with torch.no_grad():
        pred = model(init.repeat(G, 1, 1), edges.repeat(G), mot.repeat(G, 1), params)
    d = (pred.detach() - fin.repeat(G, 1, 1)).norm(dim=-1).mean(dim=-1)
    return d.reshape(G, n_obs).double().numpy()


def _argmin_parabola(x: np.ndarray, y: np.ndarray) -> float:
    """Minimiser of y(x) on a sorted grid, refined by a parabola through the 3 nearest points."""
    i = int(np.argmin(y))
    if 0 < i < len(x) - 1:
        x0, x1, x2 = x[i - 1 : i + 2]
        y0, y1, y2 = y[i - 1 : i + 2]
        den = (x0 - x1) * (x0 - x2) * (x1 - x2)
        a = (x2 * (y1 - y0) + x1 * (y0 - y2) + x0 * (y2 - y1)) / den
        b = (x2**2 * (y0 - y1) + x1**2 * (y2 - y0) + x0**2 * (y1 - y2)) / den
        if a > 0:
            return float(np.clip(-b / (2 * a), x0, x2))
    return float(x[i])


def curvature_sigma(logr: np.ndarray, loss: np.ndarray, noise_m: float = 0.001) -> float:
    """Half-width in log r where the mean-node-distance profile (m) rises by `noise_m` over its
    minimum (a parabola fitted to the profile): the loss-curvature uncertainty of log r. inf
    for a flat or concave profile (the observations do not tell the ratio)."""
    x, y = np.asarray(logr, dtype=np.float64), np.asarray(loss, dtype=np.float64)
    if len(x) < 3 or np.ptp(x) <= 0:
        return math.inf
    a = float(np.polyfit(x, y, 2)[0])
    return math.sqrt(noise_m / a) if a > 1e-12 else math.inf


def _bootstrap(logr: np.ndarray, L: np.ndarray, rng: np.random.Generator, n: int = 200):
    """Bootstrap over observations of the argmin of the mean profile -> (sigma log r, q05, q95)."""
    n_obs = L.shape[1]
    if n_obs < 2:
        return math.nan, math.nan, math.nan
    est = []
    for _ in range(n):
        idx = rng.integers(0, n_obs, n_obs)
        est.append(_argmin_parabola(logr, L[:, idx].mean(axis=1)))
    est = np.array(est)
    q05, q95 = np.exp(np.quantile(est, 0.05)), np.exp(np.quantile(est, 0.95))
    return float(est.std()), float(q05), float(q95)


def _grid(model, obs, length, mass, *, n_coarse, n_fine):
    """Coarse grid over the whole log r range, then a fine grid around the best cell."""
    lo, hi = math.log(R_MIN), math.log(R_MAX)
    g1 = np.linspace(lo, hi, n_coarse)
    L1 = _per_obs_loss(model, np.exp(g1), obs, length, mass)
    step = g1[1] - g1[0]
    c = _argmin_parabola(g1, L1.mean(axis=1))
    g2 = np.linspace(max(lo, c - 1.5 * step), min(hi, c + 1.5 * step), n_fine)
    L2 = _per_obs_loss(model, np.exp(g2), obs, length, mass)
    g = np.concatenate([g1, g2])
    L = np.concatenate([L1, L2])
    o = np.argsort(g)
    return g[o], L[o]


class SimpleAdam:
    """Adam (default betas) on a few tensors.

    torch.optim.Adam's first step costs ~1 s of imports.
    """

    def __init__(self, tensors: list[torch.Tensor], *, lr: float) -> None:
        """Tensors with requires_grad, learning rate."""
        self.tensors, self.lr, self.k = tensors, lr, 0
        self.m = [torch.zeros_like(t) for t in tensors]
        self.v = [torch.zeros_like(t) for t in tensors]

    def zero_grad(self) -> None:
        """Forget the gradients."""
        for t in self.tensors:
            t.grad = None

    @torch.no_grad()
    def step(self) -> None:
        """One Adam update from the tensors' .grad."""
        self.k += 1
        b1, b2 = 0.9, 0.999
        for t, m, v in zip(self.tensors, self.m, self.v, strict=True):
            if t.grad is None:
                continue
            m.mul_(b1).add_(t.grad, alpha=1 - b1)
            v.mul_(b2).addcmul_(t.grad, t.grad, value=1 - b2)
            denom = (v / (1 - b2**self.k)).sqrt_().add_(1e-8)
            t.addcdiv_(m, denom, value=-self.lr / (1 - b1**self.k))


def _gradient(model, obs, length, mass, *, starts, steps, lr, rng, init_ratio=None):
    """Adam on sigmoid-bounded (kd, kb), `starts` starts x all observations in one batch.

    With `init_ratio` (a warm start: the last estimate) the starts lie within +-0.5 of its
    log r, else they spread over the whole log r range."""
    init, edges, mot, fin = obs
    n_obs = init.shape[0]
    dtype = init.dtype
    if init_ratio is not None:
        c = math.log(float(np.clip(init_ratio, R_MIN, R_MAX)))
        lr0 = c + (np.linspace(-0.5, 0.5, starts) if starts > 1 else np.zeros(1))
        lr0 = np.clip(lr0, math.log(R_MIN) + 0.05, math.log(R_MAX) - 0.05)
    else:  # starts spread over log r
        lr0 = np.linspace(math.log(R_MIN) + 0.7, math.log(R_MAX) - 0.7, starts)
        lr0 = lr0 + rng.normal(0, 0.1, starts)
    kd0 = np.array([split_ratio(math.exp(v))[0] for v in lr0])
    kb0 = np.clip(np.exp(lr0) * kd0, KB_RANGE[0] * 1.02, KB_RANGE[1] * 0.98)
    kd0 = np.clip(kd0, KD_RANGE[0] * 1.02, KD_RANGE[1] * 0.98)

    def logit(v, lo, hi):
        p = (v - lo) / (hi - lo)
        return np.log(p / (1 - p))

    a = torch.tensor(logit(kd0, *KD_RANGE), dtype=dtype, requires_grad=True)
    b = torch.tensor(logit(kb0, *KB_RANGE), dtype=dtype, requires_grad=True)
    opt = SimpleAdam([a, b], lr=lr)
    init_b, E, M, F = (
        init.repeat(starts, 1, 1),
        edges.repeat(starts),
        mot.repeat(starts, 1),
        fin.repeat(starts, 1, 1),
    )
    lm = torch.tensor([[length, mass]], dtype=dtype).expand(starts * n_obs, 2)
    curve: list[float] = []
    for _ in range(steps):
        kd = KD_RANGE[0] + (KD_RANGE[1] - KD_RANGE[0]) * torch.sigmoid(a)
        kb = KB_RANGE[0] + (KB_RANGE[1] - KB_RANGE[0]) * torch.sigmoid(b)
        params = torch.cat([torch.stack([kd, kb], 1).repeat_interleave(n_obs, 0), lm], 1)
        pred = model(init_b, E, M, params)
        per = ((pred - F) ** 2).sum(-1).mean(-1).reshape(starts, n_obs).mean(1)  # m^2 per start
        opt.zero_grad()
        per.sum().backward()
        opt.step()
        curve.append(float(per.detach().min().sqrt()))
    with torch.no_grad():
        kd = KD_RANGE[0] + (KD_RANGE[1] - KD_RANGE[0]) * torch.sigmoid(a)
        kb = KB_RANGE[0] + (KB_RANGE[1] - KB_RANGE[0]) * torch.sigmoid(b)
    ratios = (kb / kd).double().numpy()
    return ratios, curve


def estimate_params(  # noqa: PLR0913 - the estimator's knobs, keyword-only with defaults
    observations: Sequence[Observation],
    *,
    length: float,
    mass: float,
    model: Model,
    method: str = "gradient",
    n_coarse: int = 17,
    n_fine: int = 9,
    starts: int = 4,
    steps: int = 60,
    lr: float = 0.15,
    seed: int = 0,
    init_ratio: float | None = None,
    fit: bool = True,
) -> Estimate:
    """[(initial (16,2) m, edge, motion (3,), final (16,2) m), ...] -> Estimate of kd, kb, kb/kd.

    method "grid": forward passes only (any model); "gradient": Adam through a differentiable model
    (falls back to "grid" for a model without gradients, reported in `method`). `init_ratio`:
    warm-start the gradient's starts around this kb/kd (the last estimate of a session).
    `fit`: fit both shapes of every observation to `length` first (`fit_length`).
    """
    if method not in ("gradient", "grid"):
        raise ValueError(f"method: expected 'gradient' or 'grid', got {method!r}")
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    dtype = torch.float32 if is_differentiable(model) else torch.float64
    obs = _stack(observations, float(length), float(mass), dtype, fit=fit)
    used = method
    if method == "gradient" and not is_differentiable(model):
        used = "grid (model has no gradients)"
    if used == "gradient":
        ratios, curve = _gradient(
            model,
            obs,
            length,
            mass,
            starts=starts,
            steps=steps,
            lr=lr,
            rng=rng,
            init_ratio=init_ratio,
        )
        # profile around the candidates: picks the best start and gives the uncertainty
        cands = np.log(np.clip(ratios, R_MIN, R_MAX))
        Lc = _per_obs_loss(model, np.exp(cands), obs, length, mass)
        c = float(cands[int(np.argmin(Lc.mean(axis=1)))])
        g = np.linspace(c - 0.4, c + 0.4, 9)
        g = np.clip(g, math.log(R_MIN), math.log(R_MAX))
        g = np.unique(g)
        L = _per_obs_loss(model, np.exp(g), obs, length, mass)
        logr = _argmin_parabola(g, L.mean(axis=1)) if len(g) >= 3 else c
    else:
        g, L = _grid(model, obs, length, mass, n_coarse=n_coarse, n_fine=n_fine)
        curve = [float(v) for v in L.mean(axis=1)]
        logr = _argmin_parabola(g, L.mean(axis=1))
    sigma, q05, q95 = _bootstrap(g, L, rng)
    ratio = float(math.exp(logr))
    kd, kb = split_ratio(ratio)
    loss = float(_per_obs_loss(model, np.array([ratio]), obs, length, mass).mean())
    return Estimate(
        kd=kd,
        kb=kb,
        ratio=ratio,
        ratio_uncertainty=sigma,
        loss=loss,
        loss_curve=curve,
        method=used,
        seconds=time.perf_counter() - t0,
        ratio_interval=(q05, q95),
        profile=[(float(math.exp(x)), float(y)) for x, y in zip(g, L.mean(axis=1), strict=True)],
    )


def random_probe_actions(n: int, rng: np.random.Generator) -> list[dict]:
    """n random valid probing actions (D5.5: displacement 5-10 cm, rotation within +-pi/4)."""
    out = []
    for _ in range(n):
        d = rng.uniform(0.05, 0.10)
        phi = rng.uniform(-math.pi, math.pi)
        out.append(
            {
                "edge": int(rng.integers(0, N_EDGES)),
                "dx": d * math.cos(phi),
                "dy": d * math.sin(phi),
                "dtheta": float(rng.uniform(-math.pi / 4, math.pi / 4)),
            }
        )
    return out
