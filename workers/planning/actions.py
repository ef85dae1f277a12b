"""Best-action search (D5.5 section 3.4.2): n-1 = 15 edge optimisations in one batch.

Every edge gets `restarts` starts: the heuristic move of the edge onto its place in the target
(full, half, without the turn) and random ones around it (`heuristic_starts`). With the shipped
network (NeuralModel.search_kernel) the continuous part (dx, dy, dtheta) follows projected Adam
on the folded network with hand-written gradients (workers.planning.fastsearch: no autograd,
successive halving of the restarts, early stop); every iterate is valid. Another differentiable
model gets Adam through autograd on an unconstrained reparametrisation that maps into the valid
set ((dx, dy) = 0.10 * tanh(|q|) q / |q|, dtheta = pi/4 * tanh(w)). With a model without
gradients (the analytical simulator) a cross-entropy search replaces Adam. The chosen motions are
re-evaluated with the model itself (inference mode). With horizon 2 or 3 the first actions of the
best few candidates are expanded by the same search from their predicted shapes (a beam), and
the first action of the best sequence is returned.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from models.shapes import MAX_DISPLACEMENT, MAX_ROTATION, N_EDGES, N_NODES
from workers.planning.estimation import SimpleAdam
from workers.planning.model import Model, is_differentiable


def validate_action(action: Any) -> dict:
    """{"edge", "dx", "dy", "dtheta"} -> the same dict normalised.

    Raises ValueError naming the bad field.
    """
    if not isinstance(action, dict):
        raise ValueError("action: expected a dict with edge, dx, dy, dtheta")
    try:
        edge = action["edge"]
        dx, dy, dth = (float(action[k]) for k in ("dx", "dy", "dtheta"))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError("action: needs edge (int) and numeric dx, dy, dtheta") from exc
    if isinstance(edge, bool) or not float(edge).is_integer() or not 0 <= int(edge) <= N_EDGES - 1:
        raise ValueError(f"action.edge: {edge!r} is not an integer in [0, {N_EDGES - 1}]")
    if not all(math.isfinite(v) for v in (dx, dy, dth)):
        raise ValueError("action: dx, dy, dtheta must be finite")
    if math.hypot(dx, dy) > MAX_DISPLACEMENT + 1e-9:
        raise ValueError(f"action: displacement {math.hypot(dx, dy):.4f} m exceeds 0.10 m")
    if abs(dth) > MAX_ROTATION + 1e-9:
        raise ValueError(f"action.dtheta: {dth:.4f} rad exceeds pi/4")
    return {"edge": int(edge), "dx": dx, "dy": dy, "dtheta": dth}


def _wrap(a: float) -> float:
    """Angle wrapped to [-pi, pi]."""
    return float((a + math.pi) % (2 * math.pi) - math.pi)


def grasp_poses(shape: np.ndarray, action: dict) -> tuple[tuple[float, float, float], tuple]:
    """(16, 2) m shape, action -> gripper (x, y, yaw) before and after: edge midpoint and yaw."""
    S = np.asarray(shape, dtype=np.float64)
    e = int(action["edge"])
    p0, p1 = S[e], S[e + 1]
    mid = 0.5 * (p0 + p1)
    yaw = math.atan2(p1[1] - p0[1], p1[0] - p0[0])
    before = (float(mid[0]), float(mid[1]), _wrap(yaw))
    after = (
        float(mid[0] + action["dx"]),
        float(mid[1] + action["dy"]),
        _wrap(yaw + float(action["dtheta"])),
    )
    return before, after


@dataclass(frozen=True)
class BestAction:
    """The chosen action, its predicted shape (16, 2) m and error m, grasp poses, candidates."""

    action: dict
    predicted: np.ndarray
    predicted_error: float
    grasp_before: tuple[float, float, float]
    grasp_after: tuple[float, float, float]
    candidates: list[dict] = field(default_factory=list)  # best per edge: action + error
    horizon: int = 1
    sequence_error: float = math.nan  # predicted error at the end of the best sequence

    def as_dict(self) -> dict:
        """JSON-able dict."""
        return {
            "action": self.action,
            "predicted": self.predicted.tolist(),
            "predicted_error": self.predicted_error,
            "grasp_before": list(self.grasp_before),
            "grasp_after": list(self.grasp_after),
            "candidates": self.candidates,
            "horizon": self.horizon,
            "sequence_error": self.sequence_error,
        }


def _to_motion(raw: torch.Tensor) -> torch.Tensor:
    """(B, 3) unconstrained -> (B, 3) valid [dx, dy, dtheta]."""
    q = raw[:, :2]
    n = q.norm(dim=1, keepdim=True).clamp_min(1e-9)
    d = MAX_DISPLACEMENT * torch.tanh(n) * q / n
    return torch.cat([d, MAX_ROTATION * torch.tanh(raw[:, 2:3])], dim=1)


def heuristic_starts(
    shapes: torch.Tensor, target: torch.Tensor, restarts: int, gen: torch.Generator
) -> torch.Tensor:
    """Start motions (S*15*R, 3) [dx, dy, dtheta], valid, ordered (start, edge, restart).

    Restart 0 moves the edge's midpoint onto the target's and turns it to the target's direction
    (clipped to the valid set), restart 1 does half of that, restart 2 the move without the turn,
    the others are random (normal, 4 cm / 0.3 rad spread) around restart 0.
    """
    S = shapes.shape[0]
    dtype = shapes.dtype
    mid = 0.5 * (shapes[:, :-1] + shapes[:, 1:])  # (S, 15, 2)
    tmid = 0.5 * (target[:-1] + target[1:])[None]
    d = tmid - mid
    link, tlink = shapes[:, 1:] - shapes[:, :-1], (target[1:] - target[:-1])[None]
    dth = torch.atan2(tlink[..., 1], tlink[..., 0]) - torch.atan2(link[..., 1], link[..., 0])
    dth = torch.remainder(dth + math.pi, 2 * math.pi) - math.pi
    full = torch.cat([d, dth[..., None]], -1)  # (S, 15, 3)
    variants = [full, 0.5 * full, full * torch.tensor([1.0, 1.0, 0.0], dtype=dtype)]
    out = []
    for r in range(restarts):
        if r < len(variants):
            out.append(variants[r])
        else:
            noise = torch.randn(S, N_EDGES, 3, generator=gen, dtype=dtype)
            out.append(full + noise * torch.tensor([0.04, 0.04, 0.3], dtype=dtype))
    u = torch.stack(out, 2).reshape(-1, 3)  # (S*15*R, 3)
    return _clip_motion(u)


def _clip_motion(m: torch.Tensor) -> torch.Tensor:
    """(B, 3) motions -> the nearest valid ones.

    Displacement scaled into the disk, turn clipped.
    """
    dmax, rmax = MAX_DISPLACEMENT * (1 - 1e-6), MAX_ROTATION * (1 - 1e-6)  # float32-safe
    n = m[:, :2].norm(dim=1, keepdim=True)
    xy = m[:, :2] * torch.clamp(dmax / n.clamp_min(1e-12), max=1.0)
    return torch.cat([xy, m[:, 2:3].clamp(-rmax, rmax)], 1)


def _to_raw(m: torch.Tensor) -> torch.Tensor:
    """Inverse of _to_motion for valid motions strictly inside the bounds: (B, 3) -> (B, 3)."""
    xy = m[:, :2]
    n = xy.norm(dim=1, keepdim=True)
    r = torch.atanh((n / MAX_DISPLACEMENT).clamp(max=0.995))
    xy = torch.where(n > 1e-9, xy * r / n.clamp_min(1e-12), xy)
    return torch.cat([xy, torch.atanh((m[:, 2:3] / MAX_ROTATION).clamp(-0.995, 0.995))], 1)


def _search(
    model: Model,
    shapes: torch.Tensor,  # (S, 16, 2) start shapes
    target: torch.Tensor,  # (16, 2)
    params: torch.Tensor,  # (4,)
    *,
    restarts: int,
    steps: int,
    lr: float,
    gen: torch.Generator,
    differentiable: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Search from every start shape over 15 edges x restarts -> best per (start, edge):
    motion (S, 15, 3), predicted (S, 15, 16, 2), error (S, 15) m."""
    S = shapes.shape[0]
    E, R = N_EDGES, restarts
    B = S * E * R
    dtype = shapes.dtype
    sh = shapes.repeat_interleave(E * R, 0)
    edge = torch.arange(E).repeat_interleave(R).repeat(S)
    par = params.to(dtype)[None].expand(B, 4)
    tgt = target.to(dtype)[None]

    def err(pred: torch.Tensor) -> torch.Tensor:
        return (pred - tgt).norm(dim=-1).mean(-1)

    start = heuristic_starts(shapes, target.to(dtype), R, gen)
    kernel = getattr(model, "search_kernel", None)
    kernel = kernel() if (differentiable and callable(kernel)) else None
    if kernel is not None:  # the shipped network, folded: hand-written gradients, no autograd
        from workers.planning.fastsearch import adam_search

        ctx = kernel.prepare(sh, edge, par, tgt.expand(B, N_NODES, 2))
        mot, _ = adam_search(
            kernel,
            ctx,
            start / torch.tensor([MAX_DISPLACEMENT, MAX_DISPLACEMENT, MAX_ROTATION], dtype=dtype),
            steps=steps,
            lr=lr,
            group=R,
        )
        mot = _clip_motion(mot)
        with torch.inference_mode():
            pred = model(sh, edge, mot, par)
            e = err(pred)
    elif differentiable:
        raw = _to_raw(start).requires_grad_(True)
        opt = SimpleAdam([raw], lr=lr)
        for _ in range(steps):
            pred = model(sh, edge, _to_motion(raw), par)
            loss = ((pred - tgt) ** 2).sum(-1).mean(-1)
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
        with torch.no_grad():
            mot = _to_motion(raw)
            pred = model(sh, edge, mot, par)
            e = err(pred)
    else:  # cross-entropy method over the raw parameters, `steps` counts model batches
        mu = _to_raw(start)
        sig = torch.full_like(mu, 0.6)
        best_e = torch.full((B,), math.inf, dtype=dtype)
        best_m = _to_motion(mu)
        best_p = sh.clone()
        for k in range(max(1, steps)):
            cand = mu if k == 0 else mu + sig * torch.randn(B, 3, generator=gen, dtype=dtype)
            mot = _to_motion(cand)
            with torch.no_grad():
                pred = model(sh, edge, mot, par)
            e = err(pred)
            better = e < best_e
            best_e = torch.where(better, e, best_e)
            best_m = torch.where(better[:, None], mot, best_m)
            best_p = torch.where(better[:, None, None], pred, best_p)
            mu = torch.where(better[:, None], cand, mu)
            sig = sig * 0.7
        mot, pred, e = best_m, best_p, best_e
    e = e.reshape(S, E, R)
    k = e.argmin(dim=2)  # best restart per (start, edge)
    idx = (torch.arange(S)[:, None] * E * R + torch.arange(E)[None] * R + k).reshape(-1)
    return (
        mot[idx].reshape(S, E, 3).detach(),
        pred[idx].reshape(S, E, N_NODES, 2).detach(),
        e.gather(2, k[..., None])[..., 0].detach(),
    )


def best_action(
    shape: np.ndarray,
    target: np.ndarray,
    params: np.ndarray,
    *,
    model: Model,
    restarts: int = 4,
    steps: int = 50,
    horizon: int = 1,
    beam: int = 3,
    lr: float = 0.15,
    seed: int = 0,
) -> BestAction:
    """(16, 2) m shape, (16, 2) m target, params (4,) [kd, kb, length, mass] -> BestAction.

    The single valid action whose predicted result is closest (mean node distance) to the target,
    or with horizon 2|3 the first action of the best predicted sequence.
    """
    S0 = np.asarray(shape, dtype=np.float64)
    T0 = np.asarray(target, dtype=np.float64)
    P0 = np.asarray(params, dtype=np.float64).reshape(-1)
    if S0.shape != (N_NODES, 2) or not np.all(np.isfinite(S0)):
        raise ValueError(f"shape: expected finite (16, 2), got {S0.shape}")
    if T0.shape != (N_NODES, 2) or not np.all(np.isfinite(T0)):
        raise ValueError(f"target: expected finite (16, 2), got {T0.shape}")
    if P0.shape != (4,) or not np.all(P0 > 0):
        raise ValueError("params: expected 4 positive numbers [kd, kb, length, mass]")
    if horizon not in (1, 2, 3):
        raise ValueError(f"horizon: expected 1, 2 or 3, got {horizon}")
    if restarts < 1 or steps < 0:
        raise ValueError("restarts must be >= 1 and steps >= 0")
    diff = is_differentiable(model)
    dtype = torch.float32 if diff else torch.float64
    gen = torch.Generator().manual_seed(seed)
    shape_t = torch.as_tensor(S0, dtype=dtype)[None]
    target_t = torch.as_tensor(T0, dtype=dtype)
    params_t = torch.as_tensor(P0, dtype=dtype)
    mot, pred, err = _search(
        model,
        shape_t,
        target_t,
        params_t,
        restarts=restarts,
        steps=steps,
        lr=lr,
        gen=gen,
        differentiable=diff,
    )
    mot, pred, err = mot[0], pred[0], err[0]  # (15, 3), (15, 16, 2), (15,)
    first = int(err.argmin())
    seq_err = float(err[first])
    if horizon > 1:
        k = min(beam, N_EDGES)
        top = torch.argsort(err)[:k]
        frontier, origin = pred[top], top.clone()  # (k, 16, 2), first-action edge of each
        cand_first, cand_err = [top], [err[top]]  # a sequence may also stop early
        for _ in range(horizon - 1):
            _, p2, e2 = _search(
                model,
                frontier,
                target_t,
                params_t,
                restarts=restarts,
                steps=steps,
                lr=lr,
                gen=gen,
                differentiable=diff,
            )
            flat = e2.reshape(-1)
            order = torch.argsort(flat)[:k]
            frontier = p2.reshape(-1, N_NODES, 2)[order]
            origin = origin[order // N_EDGES]
            cand_first.append(origin)
            cand_err.append(flat[order])
        cand_first, cand_err = torch.cat(cand_first), torch.cat(cand_err)
        j = int(cand_err.argmin())
        first = int(cand_first[j])
        seq_err = float(cand_err[j])
    action = {
        "edge": first,
        "dx": float(mot[first, 0]),
        "dy": float(mot[first, 1]),
        "dtheta": float(mot[first, 2]),
    }
    action = validate_action(action)
    before, after = grasp_poses(S0, action)
    cands = [
        {
            "edge": e,
            "dx": float(mot[e, 0]),
            "dy": float(mot[e, 1]),
            "dtheta": float(mot[e, 2]),
            "predicted_error": float(err[e]),
        }
        for e in range(N_EDGES)
    ]
    return BestAction(
        action=action,
        predicted=pred[first].double().numpy(),
        predicted_error=float(err[first]),
        grasp_before=before,
        grasp_after=after,
        candidates=cands,
        horizon=horizon,
        sequence_error=seq_err,
    )
