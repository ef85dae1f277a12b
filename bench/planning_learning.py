"""Planning sessions that learn (issue 34, "Done when" 1): the same hidden ropes, four ways.

For each hidden rope (kd, kb log-uniform over the contract's full ranges [1, 30] N*s/m and
[0.05, 1.5] N*m/rad, length 0.25-0.45 m) and each target I, L, S, U, a closed loop of `steps`
steps from the straight rope, planned with
  (a) "mid": mid-range kd = 15, kb = 0.75, never updated;
  (b) "estimated_once": estimated once from 5 random actions (before the loop, as the D5.5
      experiment does), never updated;
  (c) "learning": a session that learns from its own steps (`workers.planning.learning`, the
      functions a planning session runs: re-estimate after every executed step, warm-started);
  (d) "learning_explore": (c) whose first `explore` actions are informative ones;
  and, as the ceiling of the planner itself, "oracle": the hidden kd, kb.
Every variant holds (no action) when no action is predicted to lower the error by 0.5 mm, as a
session does. Reported: mean and worst final error per variant, and for (c), (d) the kb/kd
ratio error |r_est / r - 1| of the estimate after 1, 3 and `steps` steps (held steps count;
median, mean, max, the share within 10 %), and, as the physics' reference, `target_relaxed_mm`:
how far each target laid exactly relaxes on its hidden rope. No tolerance: every run takes all
its steps. The rope is `rope` of `workers.planning.simsystem.OPTIONS`: by default "apart", a
simulator configured apart from the one the network learned (2.5 ms steps, a batch per step
across all runs), seen through the line-graph perception on rendered masks; "mirror" is the
model's own simulator with `noise` m Gaussian node noise. Planning and estimation use the
shipped planning model.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from models.polylines import resample_by_count
from models.shapes import KB_RANGE, KD_RANGE, N_NODES
from workers.planning.estimation import estimate_params, random_probe_actions
from workers.planning.learning import (
    SessionEstimate,
    learn,
    motion_of,
    plan_next,
    step_observations,
)
from workers.planning.model import load_planning_model
from workers.planning.simsystem import (
    MIRROR,
    OPTIONS,
    RopeConfig,
    camera_above,
    perceive_rope,
    step_ropes,
    straight_rope,
)
from workers.planning.targets import target_shape

VARIANTS = ("mid", "estimated_once", "learning", "learning_explore", "oracle")
TARGET_ANGLE = {"I": math.pi / 6, "L": 0.0, "S": 0.0, "U": 0.0}
CENTRE = (0.45, 0.0)
MID = (15.0, 0.75)


CAMERA = camera_above(CENTRE)


def _execute(
    states: np.ndarray, actions: list[dict | None], params: np.ndarray, cfg: RopeConfig
) -> np.ndarray:
    """(R, n, 2) simulated ropes, R actions (None: left alone), (R, 4) hidden params -> the
    ropes after them (one batch)."""
    out = states.copy()
    idx = [i for i, a in enumerate(actions) if a is not None]
    if idx:
        out[idx] = step_ropes(states[idx], [actions[i] for i in idx], params[idx], cfg)
    return out


def _look(
    states: np.ndarray, cfg: RopeConfig, rng: np.random.Generator, previous: list
) -> np.ndarray:
    """(R, n, 2) ropes -> (R, 16, 2) what the cell sees of each; `previous` (the last seen
    shapes, node 0 kept) is updated."""
    for i, rope in enumerate(states):
        previous[i] = perceive_rope(rope, cfg, rng, camera=CAMERA, previous=previous[i])
    return np.stack(previous)


def _relaxed_targets(targets: list[np.ndarray], hidden: np.ndarray, cfg: RopeConfig) -> np.ndarray:
    """(R,) m: each target laid exactly on its hidden rope, then one action that holds the
    middle edge still (1 s) and lets go (0.5 s): how far the rope's own relaxation takes it from
    the target. What a perfect placement keeps of a stiff rope's bend; a reference, not a bound
    (an action can over-bend a rope so that it relaxes toward the target)."""
    n = cfg.n_nodes
    laid = np.stack([resample_by_count(t, n) for t in targets])
    still = [{"edge": (N_NODES - 1) // 2, "dx": 0.0, "dy": 0.0, "dtheta": 0.0}] * len(targets)
    out = step_ropes(laid, still, hidden, cfg)[:, :: cfg.nodes_per_link]
    return np.linalg.norm(out - np.stack(targets), axis=-1).mean(-1)


def _err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b, axis=-1).mean())


def _ratio_errors(
    ratio_after: list[dict[int, float]], true: list[float], after: list[int]
) -> dict[str, Any]:
    """Per run {steps taken: estimated kb/kd}, the hidden ratios -> the relative error summary
    after each number of steps."""
    out = {}
    for n in after:
        e = np.array([abs(r[n] / t - 1) for r, t in zip(ratio_after, true, strict=True) if n in r])
        if len(e) == 0:
            e = np.array([math.nan])
        out[f"after_{n}"] = {
            "median": float(np.median(e)),
            "mean": float(e.mean()),
            "max": float(e.max()),
            "within_10pct": float((e <= 0.10).mean()),
            "runs": int(np.isfinite(e).sum()),
        }
    return out


def _estimated_once(
    ropes: list[dict], model: Any, rng: np.random.Generator, cfg: RopeConfig
) -> list[SessionEstimate]:
    """(b): per rope 5 random actions from the straight rope (as seen), one estimate."""
    once = []
    for k, r in enumerate(ropes):
        state, obs = straight_rope(r["length"], cfg, CENTRE), []
        P = np.array([[r["kd"], r["kb"], r["length"], r["mass"]]])
        seen = [state[:: cfg.nodes_per_link].copy()]
        for a in random_probe_actions(5, rng):
            nxt = _execute(state[None], [a], P, cfg)[0]
            before = seen[0]
            after = _look(nxt[None], cfg, rng, seen)[0]
            obs.append((before, a["edge"], motion_of(a), after))
            state = nxt
        e = estimate_params(obs, length=r["length"], mass=r["mass"], model=model, seed=k)
        once.append(SessionEstimate(e.kd, e.kb, e.ratio, e.ratio_uncertainty, 5, e.loss, "once"))
    return once


def bench(
    *,
    n_ropes: int = 8,
    targets: str = "ILSU",
    steps: int = 10,
    explore: int = 2,
    seed: int = 0,
    noise: float = 0.001,
    margin: float = 0.0005,
    variants: tuple[str, ...] = VARIANTS,
    model_kind: str = "auto",
    horizon: int = 1,
    rope: str = "apart",
) -> dict[str, Any]:
    """-> JSON-able figures (errors in mm, ratio errors as fractions)."""
    torch.set_num_threads(1)
    cfg = replace(MIRROR, noise=noise) if rope == "mirror" else OPTIONS[rope]
    r_ = cfg.nodes_per_link
    t0 = time.perf_counter()
    model, info = load_planning_model(model_kind)
    rng = np.random.default_rng(seed)
    ropes = []
    for _ in range(n_ropes):
        kd = float(np.exp(rng.uniform(*np.log(KD_RANGE))))
        kb = float(np.exp(rng.uniform(*np.log(KB_RANGE))))
        ropes.append({"kd": kd, "kb": kb, "length": float(rng.uniform(0.25, 0.45)), "mass": 0.05})
    once = _estimated_once(ropes, model, rng, cfg)
    runs = [(ri, t) for ri in range(n_ropes) for t in targets]
    hidden = np.array(
        [[ropes[ri]["kd"], ropes[ri]["kb"], ropes[ri]["length"], 0.05] for ri, _ in runs]
    )
    target_of = [
        target_shape(t, ropes[ri]["length"], centre=CENTRE, angle=TARGET_ANGLE[t]) for ri, t in runs
    ]
    out: dict[str, Any] = {
        "model": info.get("kind"),
        "ropes": [{**r, "ratio": r["kb"] / r["kd"]} for r in ropes],
        "targets": targets,
        "steps": steps,
        "explore": explore,
        "rope": {"name": rope, **cfg.as_dict()},
        "hold_margin_m": margin,
        "horizon": horizon,
        "estimated_once_ratio_rel_error": [
            abs(e.ratio / (r["kb"] / r["kd"]) - 1) for e, r in zip(once, ropes, strict=True)
        ],
        "variants": {},
    }
    relaxed = _relaxed_targets(target_of, hidden, cfg) * 1000
    out["target_relaxed_mm"] = {
        "mean": float(relaxed.mean()),
        "worst": float(relaxed.max()),
        "per_run": {
            f"{ri}/{t}": round(float(f), 2) for (ri, t), f in zip(runs, relaxed, strict=True)
        },
    }
    for variant in variants:
        tv = time.perf_counter()
        R = len(runs)
        state = np.stack([straight_rope(ropes[ri]["length"], cfg, CENTRE) for ri, _ in runs])
        last_seen = [s[::r_].copy() for s in state]  # the cell knows where it laid each rope
        est = [
            once[ri]
            if variant == "estimated_once"
            else SessionEstimate.initial(ropes[ri]["kd"], ropes[ri]["kb"], "given")
            if variant == "oracle"
            else SessionEstimate.initial(*MID, "mid")
            for ri, _ in runs
        ]
        learning = variant.startswith("learning")
        n_explore = explore if variant == "learning_explore" else 0
        history: list[list[tuple[np.ndarray, dict | None]]] = [[] for _ in runs]
        ratio_after: list[dict[int, float]] = [{} for _ in runs]  # steps taken -> kb/kd
        errors = [[_err(state[i, ::r_], target_of[i])] for i in range(R)]
        seen_err: list[float] = []
        holds = [0] * R
        planned: list[dict | None] = [None] * R
        for k in range(steps + 1):
            seen = _look(state, cfg, rng, last_seen)
            seen_err.append(_err(seen, state[:, ::r_]))
            acts: list[dict | None] = []
            for i, (ri, _) in enumerate(runs):
                r = ropes[ri]
                executed = planned[i]  # the action the last step planned (None: held)
                history[i].append((seen[i], executed))
                if learning and executed is not None:
                    obs = step_observations(history[i])
                    est[i] = learn(
                        obs,
                        length=r["length"],
                        mass=r["mass"],
                        model=model,
                        previous=est[i],
                        seed=k,
                    )
                if k >= 1:
                    ratio_after[i][k] = est[i].ratio
                if k == steps:
                    continue  # (the last shape: learned from, not planned from)
                nxt = plan_next(
                    seen[i],
                    target_of[i],
                    est[i],
                    index=k,
                    length=r["length"],
                    mass=r["mass"],
                    model=model,
                    explore=n_explore,
                    tolerance=0.0,
                    margin=margin,
                    horizon=horizon,
                )
                holds[i] += nxt.action is None
                acts.append(nxt.action)
                planned[i] = nxt.action
            if k == steps:
                break
            state = _execute(state, acts, hidden, cfg)
            for i in range(R):
                errors[i].append(_err(state[i, ::r_], target_of[i]))
        final = np.array([e[-1] for e in errors]) * 1000
        res: dict[str, Any] = {
            "mean_final_error_mm": float(final.mean()),
            "worst_final_error_mm": float(final.max()),
            "median_final_error_mm": float(np.median(final)),
            "mean_start_error_mm": float(np.mean([e[0] for e in errors]) * 1000),
            "mean_error_per_step_mm": (np.array(errors).mean(0) * 1000).round(2).tolist(),
            "holds": int(sum(holds)),
            "perception_error_mm": 1000 * float(np.mean(seen_err)),
            "final_error_mm": {
                f"{ri}/{t}": round(float(f), 2) for (ri, t), f in zip(runs, final, strict=True)
            },
            "seconds": time.perf_counter() - tv,
        }
        if learning:
            true = [ropes[ri]["kb"] / ropes[ri]["kd"] for ri, _ in runs]
            res["ratio_rel_error"] = _ratio_errors(
                ratio_after, true, sorted({n for n in (1, 3, steps) if n <= steps})
            )
        out["variants"][variant] = res
    v = out["variants"]
    if "mid" in v and "learning" in v:
        a, c = v["mid"]["mean_final_error_mm"], v["learning"]["mean_final_error_mm"]
        out["learning_vs_mid_mean_final"] = 1 - c / a
    out["seconds"] = time.perf_counter() - t0
    return out


if __name__ == "__main__":
    import json
    import sys

    kw = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
    print(json.dumps(bench(**kw), indent=1))
