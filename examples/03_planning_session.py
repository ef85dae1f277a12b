"""Plan a rope toward a target shape against the simulator, printing the error each step.

Shows the planning loop a robot cell runs, with the pipeline's own pieces (no server):
`workers.planning.simsystem.SimulatedRope` stands in for the real rope (the analytical model
with hidden kd, kb and noisy perception), `workers.planning.targets.target_shape` makes the
target (I, L, S or U), and each step `workers.planning.actions.best_action` picks the single
valid action whose predicted result (the neural dynamics model, or the simulator itself with
`--model simulator`) is closest to the target; the rope then executes it.

    .venv/bin/python examples/03_planning_session.py --target U --steps 5
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """Command-line options (small defaults: a few seconds on one CPU core)."""
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--target", choices=["I", "L", "S", "U"], default="U")
    p.add_argument("--steps", type=int, default=5, help="actions to execute (default 5)")
    p.add_argument("--length", type=float, default=0.30, help="rope length, m (default 0.30)")
    p.add_argument("--mass", type=float, default=0.05, help="rope mass, kg (default 0.05)")
    p.add_argument("--kd", type=float, default=12.0, help="hidden damping, N*s/m (default 12)")
    p.add_argument("--kb", type=float, default=0.6, help="hidden bending, N*m/rad (default 0.6)")
    p.add_argument("--model", choices=["auto", "neural", "simulator"], default="auto")
    p.add_argument("--restarts", type=int, default=2, help="search restarts per edge")
    p.add_argument("--search-steps", type=int, default=20, help="search iterations per restart")
    p.add_argument("--seed", type=int, default=0, help="perception noise seed (default 0)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> list[float]:
    """Run the session; returns the observed shape error (m) before each step and after the
    last, len steps + 1."""
    args = parse_args(argv)
    import torch

    from models.shapes import shape_error
    from workers.planning.actions import best_action
    from workers.planning.model import load_planning_model
    from workers.planning.simsystem import SimulatedRope
    from workers.planning.targets import target_shape

    torch.set_num_threads(1)
    rope = SimulatedRope(args.length, args.mass, args.kd, args.kb, seed=args.seed)
    target = target_shape(args.target, args.length, centre=(0.45, 0.0))
    model, info = load_planning_model(args.model)
    print(f"target {args.target}, model {info['kind']}, hidden kd={args.kd} kb={args.kb}")
    errors = []
    observed = rope.observe()
    for step in range(args.steps):
        errors.append(float(shape_error(observed, target)))
        plan = best_action(
            observed,
            target,
            rope.params,
            model=model,
            restarts=args.restarts,
            steps=args.search_steps,
        )
        a = plan.action
        print(
            f"step {step}: error {errors[-1] * 1000:6.1f} mm -> edge {a['edge']:2d} "
            f"dx={a['dx']:+.3f} dy={a['dy']:+.3f} dtheta={a['dtheta']:+.2f} "
            f"(predicted {plan.predicted_error * 1000:.1f} mm)"
        )
        observed = rope.execute(a)
    errors.append(float(shape_error(observed, target)))
    print(f"final : error {errors[-1] * 1000:6.1f} mm (from {errors[0] * 1000:.1f} mm)")
    return errors


if __name__ == "__main__":
    main()
