"""Planning benchmark: estimation error/time, best-action latency, the closed-loop experiment."""

from __future__ import annotations

import time

import numpy as np
import torch

from workers.planning.actions import best_action
from workers.planning.estimation import estimate_params, random_probe_actions
from workers.planning.experiment import run_experiment
from workers.planning.model import is_differentiable, load_planning_model
from workers.planning.simsystem import SimulatedRope
from workers.planning.targets import target_shape


def bench(
    *, model_kind: str = "auto", experiment: bool = True, seed: int = 0, dtype: str = "auto"
) -> dict:
    """-> JSON-able figures (the model used is reported: neural when its weights load; its
    calls without a gradient in `dtype`, `NeuralModel`)."""
    torch.set_num_threads(1)
    model, info = load_planning_model(model_kind, dtype=dtype)
    diff = is_differentiable(model)
    rng = np.random.default_rng(seed)
    out: dict = {"model": info.get("kind"), "differentiable": diff}
    # estimation: 5 noisy observations per rope (1 mm), 6 ropes drawn over the contract range
    ropes = []
    for _ in range(6):
        kd, kb, length = rng.uniform(1, 30), rng.uniform(0.05, 1.5), rng.uniform(0.3, 0.45)
        rope = SimulatedRope(length, 0.05, kd, kb, seed=int(rng.integers(1 << 30)))
        obs = []
        for a in random_probe_actions(5, rng):
            before = rope.observe()
            after = rope.execute(a)
            obs.append((before, a["edge"], np.array([a["dx"], a["dy"], a["dtheta"]]), after))
        ropes.append((obs, length, kb / kd))
    out["estimation"] = {}
    for method in ("gradient", "grid"):
        errs, secs = [], []
        for obs, length, ratio in ropes:
            est = estimate_params(obs, length=length, mass=0.05, model=model, method=method)
            errs.append(abs(est.ratio / ratio - 1))
            secs.append(est.seconds)
        out["estimation"][method] = {
            "method": est.method,
            "ratio_rel_error_median": float(np.median(errs)),
            "ratio_rel_error_max": float(np.max(errs)),
            "seconds_p50": float(np.median(secs)),
            "seconds_max": float(np.max(secs)),
        }
    # best-action latency
    rope = SimulatedRope(0.44, 0.05, 8.0, 0.1)
    shape = rope.observe()
    tgt = target_shape("S", 0.44, centre=tuple(shape.mean(axis=0)))
    params = np.array([8.0, 0.1, 0.44, 0.05])
    for h in (1, 2):
        ts = []
        kw = {} if diff else {"steps": 3}
        for k in range(9 if diff else 2):
            t0 = time.perf_counter()
            best_action(shape, tgt, params, model=model, horizon=h, seed=k, **kw)
            ts.append(time.perf_counter() - t0)
        out[f"best_action_h{h}_p50_s"] = float(np.median(ts))
    if experiment:
        res = run_experiment(model=model, seed=seed)
        out["experiment"] = {
            "summary": res["summary"],
            "final_error_mm": {
                f"{r['length']:.2f}/{r['shape']}/{r['params']}": round(r["final_error"] * 1000, 2)
                for r in res["runs"]
            },
            "ratio_rel_error": [r["ratio_rel_error"] for r in res["ropes"]],
            "seconds": res["seconds"],
        }
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=1))
