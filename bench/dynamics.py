"""Benchmark of the DLO models: simulator speed, neural model accuracy and speed-up."""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from models.dynamics import DEFAULT_WEIGHTS, load_dynamics
from models.shapes import PARAM_RANGES
from models.simulator import simulate, straight_shape
from workers.planning.model import NeuralModel
from workers.synth.dlo_data import generate_samples, sample_actions


def _straight_set(length: float, n: int, rng: np.random.Generator):
    params = np.stack(
        [
            rng.uniform(*PARAM_RANGES[k], n) if k != "length" else np.full(n, length)
            for k in ("kd", "kb", "length", "mass")
        ],
        axis=1,
    )
    shape = straight_shape(torch.as_tensor(params[:, 2])).numpy()
    th = rng.uniform(-math.pi, math.pi, n)
    rot = np.stack(
        [np.stack([np.cos(th), -np.sin(th)], -1), np.stack([np.sin(th), np.cos(th)], -1)], -2
    )
    shape = np.einsum("bij,bnj->bni", rot, shape - shape.mean(1, keepdims=True)) + 0.5
    edge, motion = sample_actions(rng, n)
    t = [torch.as_tensor(a) for a in (shape, edge, motion, params)]
    final = simulate(*t)
    return [x.float() if x.is_floating_point() else x for x in t], final.float()


def _errors(net, inputs, final) -> dict:
    with torch.no_grad():
        pred = net(*inputs)
    err = (pred - final).norm(dim=-1).mean(-1).numpy() * 1e3
    return {
        "mean_mm": float(err.mean()),
        "p95_mm": float(np.quantile(err, 0.95)),
        "n": int(err.shape[0]),
    }


def bench(
    *,
    threads: int = 1,
    batch: int = 1024,
    n_heldout: int = 2048,
    seed: int = 9001,
    sim_repeats: int = 2,
    dtype: str = "auto",
) -> dict:
    """Simulator samples/s at `batch`, neural errors (held-out, straight 30/44 cm), speed-up;
    the network's calls without a gradient in `dtype` (`NeuralModel`).

    One thread by default: on the shared 2-core machine two torch threads oversubscribe the
    cores and ran both models many times slower (pass threads=2 to measure that).
    """
    torch.set_num_threads(threads)
    rng = np.random.default_rng(seed)
    p = np.stack([rng.uniform(*PARAM_RANGES[k], batch) for k in ("kd", "kb", "length", "mass")], 1)
    edge, motion = sample_actions(rng, batch)
    sim_in = [
        torch.as_tensor(a)
        for a in (straight_shape(torch.as_tensor(p[:, 2])).numpy(), edge, motion, p)
    ]
    sim_s = math.inf
    for _ in range(sim_repeats):  # best of a few: the machine is shared
        t0 = time.perf_counter()
        simulate(*sim_in)
        sim_s = min(sim_s, time.perf_counter() - t0)
    out: dict = {
        "threads": threads,
        "batch": batch,
        "simulator_samples_per_s": batch / sim_s,
        "simulator_seconds": sim_s,
    }
    if not DEFAULT_WEIGHTS.exists():
        out["neural"] = "no shipped weights"
        return out
    net, manifest = load_dynamics()
    out["weights_sha256"] = manifest["weights_sha256"]
    d = generate_samples(n_heldout, seed=seed, batch=batch)  # a seed no training shard uses
    inputs = [torch.as_tensor(d[k]) for k in ("init", "edge", "motion", "params")]
    out["heldout"] = _errors(net, inputs, torch.as_tensor(d["final"]))
    for length in (0.30, 0.44):
        inp, fin = _straight_set(length, 200, rng)
        out[f"straight_{int(round(length * 100))}cm"] = _errors(net, inp, fin)
    nin = [x[:batch] for x in inputs]
    # as the planners call it (NeuralModel: a frozen trace for calls without gradients), and
    # the module itself (float32), alternated
    model = NeuralModel(net, manifest, dtype=dtype)
    # the speed-up is of calls without a gradient, in the precision they run in here (bfloat16
    # hidden layers where the CPU has it natively, else int8 ones where it can): their own
    # held-out error beside the module's
    out["heldout_forward_only"] = _errors(model, inputs, torch.as_tensor(d["final"]))
    out["neural_forward_dtype"] = model.precision  # (after a call: float32 where it fell back)
    best = {"model": math.inf, "module": math.inf}
    with torch.no_grad():
        model(*nin), net(*nin)
        for _ in range(20):
            for name, fn in (("model", model), ("module", net)):
                t0 = time.perf_counter()
                fn(*nin)
                best[name] = min(best[name], time.perf_counter() - t0)
    out["neural_samples_per_s"] = batch / best["model"]
    out["neural_module_samples_per_s"] = batch / best["module"]
    out["speedup"] = sim_s / best["model"]
    return out


if __name__ == "__main__":
    import json

    print(json.dumps(bench(), indent=2))
