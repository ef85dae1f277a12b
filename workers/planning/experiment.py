"""The D5.5 section 3.5 experiment on a simulated system: estimate, then reach I, L, S, U.

An experiment that is not its own mirror: the rope is `workers.planning.simsystem.APART` by
default, a simulator configured apart from the one the network learned (2.5 ms steps instead of
10; as options `apart_fine`, 31 nodes instead of 16, and `apart_friction`, Coulomb friction on
the table), and the cell sees it through the real perception, the line-graph pipeline on masks
rendered by a camera above the table, not through noise added to the true nodes. Per rope
length: hidden kd, kb drawn log-uniformly from the contract's full ranges (KD_RANGE, KB_RANGE);
kb/kd estimated from 5 random actions on the simulated rope; then, starting straight each time,
every target shape is pursued closed loop (observe, plan best action, execute unless it is
predicted to make things worse, see `hold`) for `steps` actions, once with the estimated
parameters and once with the mid ones (kd 15, kb 0.75); the same hidden rope for both.
`rope=MIRROR` and a narrow `hidden` give the old mirror experiment back.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from models.shapes import KB_RANGE, KD_RANGE
from workers.planning.actions import best_action
from workers.planning.estimation import estimate_params, random_probe_actions
from workers.planning.model import Model, is_differentiable, load_planning_model
from workers.planning.simsystem import APART, OPTIONS, RopeConfig, SimulatedRope
from workers.planning.targets import target_shape

MID_PARAMS = (15.0, 0.75)
TARGET_ANGLE = {"I": math.pi / 6, "L": 0.0, "S": 0.0, "U": 0.0}


def _err(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(np.asarray(a) - np.asarray(b), axis=1).mean())


def _look(sim: SimulatedRope, seen: np.ndarray, errs: list[float]) -> np.ndarray:
    """What the cell saw, with its node error against the true rope noted in `errs` (m)."""
    errs.append(_err(seen, sim.state))
    return seen


def run_experiment(
    *,
    lengths: tuple[float, ...] = (0.30, 0.44),
    shapes: str = "ILSU",
    steps: int = 10,
    param_sets: tuple[str, ...] = ("estimated", "mid"),
    seed: int = 0,
    mass: float = 0.05,
    model: Model,
    progress: Callable[[float, str], None] | None = None,
    planner: dict[str, Any] | None = None,
    hidden: tuple[tuple[float, float], tuple[float, float]] = (KD_RANGE, KB_RANGE),
    hold: float = 0.0005,
    rope: RopeConfig = APART,
) -> dict:
    """Run the experiment -> dict with per-rope estimates and per-run error per step (m).

    With `hold` > 0 a planned action whose predicted error (with a lookahead: the predicted error
    at the end of its sequence) is not at least `hold` m below the observed error is not executed:
    the rope is left as it is for that step (recorded as action None), as a robot would stop
    touching a rope it can only make worse. hold=0 executes every planned action.
    """
    for p in param_sets:
        if p not in ("estimated", "mid"):
            raise ValueError(f"param_sets: unknown {p!r}")
    (kd_lo, kd_hi), (kb_lo, kb_hi) = hidden
    if not (
        KD_RANGE[0] <= kd_lo <= kd_hi <= KD_RANGE[1]
        and KB_RANGE[0] <= kb_lo <= kb_hi <= KB_RANGE[1]
    ):
        raise ValueError(f"hidden: {hidden} not inside kd {KD_RANGE}, kb {KB_RANGE}")
    for s in shapes:
        if s not in TARGET_ANGLE:
            raise ValueError(f"shapes: unknown {s!r}")
    diff = is_differentiable(model)
    planner = dict(
        planner or ({"restarts": 4, "steps": 50} if diff else {"restarts": 4, "steps": 3})
    )
    rng = np.random.default_rng(seed)
    total = len(lengths) * (1 + len(shapes) * len(param_sets))
    done = 0
    t0 = time.perf_counter()
    ropes, runs = [], []

    def tick(msg: str) -> None:
        nonlocal done
        done += 1
        if progress is not None:
            progress(done / total, msg)

    for li, length in enumerate(lengths):
        kd = float(np.exp(rng.uniform(*np.log(hidden[0]))))
        kb = float(np.exp(rng.uniform(*np.log(hidden[1]))))
        rope_seed = int(rng.integers(0, 2**31))
        sim = SimulatedRope(length, mass, kd, kb, seed=rope_seed, config=rope)
        seen_err: list[float] = []
        obs = []
        for a in random_probe_actions(5, rng):
            before = _look(sim, sim.observe(), seen_err)
            after = _look(sim, sim.execute(a), seen_err)
            obs.append((before, a["edge"], np.array([a["dx"], a["dy"], a["dtheta"]]), after))
        est = estimate_params(
            obs,
            length=length,
            mass=mass,
            model=model,
            method="gradient" if diff else "grid",
            seed=seed + li,
        )
        ropes.append(
            {
                "length": length,
                "mass": mass,
                "hidden_kd": kd,
                "hidden_kb": kb,
                "hidden_ratio": kb / kd,
                "estimate": est.as_dict(),
                "ratio_rel_error": est.ratio / (kb / kd) - 1.0,
            }
        )
        tick(f"rope {length} estimated")
        for shape_kind in shapes:
            for pset in param_sets:
                sim.reset()
                start = sim.state.copy()
                target = target_shape(
                    shape_kind,
                    length,
                    centre=tuple(start.mean(axis=0)),
                    angle=TARGET_ANGLE[shape_kind],
                )
                params = np.array(
                    [est.kd, est.kb, length, mass]
                    if pset == "estimated"
                    else [*MID_PARAMS, length, mass]
                )
                errors = [_err(sim.state, target)]
                predicted, actions = [], []
                obs_shape = _look(sim, sim.observe(), seen_err)
                for k in range(steps):
                    ba = best_action(
                        obs_shape, target, params, model=model, seed=seed + k, **planner
                    )
                    expect = ba.predicted_error if ba.horizon == 1 else ba.sequence_error
                    if hold > 0 and expect > _err(obs_shape, target) - hold:
                        obs_shape = _look(
                            sim, sim.observe(), seen_err
                        )  # leave the rope; look again
                        actions.append(None)
                    else:
                        obs_shape = _look(sim, sim.execute(ba.action), seen_err)
                        actions.append(ba.action)
                    errors.append(_err(sim.state, target))
                    predicted.append(ba.predicted_error)
                runs.append(
                    {
                        "length": length,
                        "shape": shape_kind,
                        "params": pset,
                        "planning_params": params.tolist(),
                        "errors": errors,
                        "predicted_errors": predicted,
                        "actions": actions,
                        "final_error": errors[-1],
                        "best_error": min(errors),
                    }
                )
                tick(f"rope {length} {shape_kind} {pset}: {errors[-1] * 1000:.1f} mm")
        ropes[-1]["perception_error_mm"] = 1000 * float(np.mean(seen_err))
    summary = {}
    for pset in param_sets:
        fin = [r["final_error"] for r in runs if r["params"] == pset]
        summary[pset] = {
            "mean_final_error": float(np.mean(fin)),
            "max_final_error": float(np.max(fin)),
        }
    return {
        "ropes": ropes,
        "runs": runs,
        "summary": summary,
        "steps": steps,
        "seconds": time.perf_counter() - t0,
        "planner": planner,
        "differentiable_model": diff,
        "hidden_ranges": {"kd": list(hidden[0]), "kb": list(hidden[1])},
        "rope": rope.as_dict(),
        "perception_error_mm": float(np.mean([r["perception_error_mm"] for r in ropes])),
    }


def plot_experiment(result: dict, path: Path) -> None:
    """Error per step for every rope and shape (estimated solid, mid dashed) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    lengths = sorted({r["length"] for r in result["runs"]})
    shapes = sorted({r["shape"] for r in result["runs"]}, key="ILSU".index)
    fig, axes = plt.subplots(
        len(lengths), len(shapes), figsize=(3.2 * len(shapes), 2.8 * len(lengths)), squeeze=False
    )
    for r in result["runs"]:
        ax = axes[lengths.index(r["length"])][shapes.index(r["shape"])]
        ax.plot(
            np.array(r["errors"]) * 1000,
            "-o" if r["params"] == "estimated" else "--s",
            ms=3,
            label=r["params"],
        )
        ax.set_title(f"{r['shape']}, {r['length'] * 100:.0f} cm")
        ax.set_xlabel("action")
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        ax.set_ylabel("error [mm]")
        ax.grid(alpha=0.3)
    axes[0][0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """CLI: python -m workers.planning.experiment --out DIR."""
    import torch

    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--model", default="auto", choices=["auto", "neural", "simulator", "surrogate"])
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shapes", default="ILSU")
    ap.add_argument("--horizon", type=int, default=1)
    ap.add_argument("--rope", default="apart", choices=sorted(OPTIONS))
    ap.add_argument(
        "--narrow",
        action="store_true",
        help="hidden kd in [6, 12], kb in [0.06, 0.15] (like D5.5's ropes), not the full ranges",
    )
    args = ap.parse_args(argv)
    model, info = load_planning_model(args.model)
    planner = None
    if args.horizon != 1:
        planner = (
            {"restarts": 4, "steps": 50}
            if is_differentiable(model)
            else {"restarts": 4, "steps": 3}
        )
        planner["horizon"] = args.horizon
    res = run_experiment(
        steps=args.steps,
        seed=args.seed,
        shapes=args.shapes,
        model=model,
        planner=planner,
        rope=OPTIONS[args.rope],
        **({"hidden": ((6.0, 12.0), (0.06, 0.15))} if args.narrow else {}),
        progress=lambda f, m: print(f"{f * 100:5.1f}% {m}", flush=True),
    )
    res["model"] = {k: v for k, v in info.items() if k != "manifest"}
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "experiment.json").write_text(json.dumps(res, indent=1))
    plot_experiment(res, args.out / "experiment.png")
    print(json.dumps(res["summary"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
