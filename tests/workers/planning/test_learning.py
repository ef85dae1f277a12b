"""Sessions that learn, as pure functions: steps -> observations, the warm-started re-estimate
moving toward the hidden ratio with a finite uncertainty, informative actions that tell the
hypotheses apart better than random ones, and the hold / reached decision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from workers.planning.estimation import random_probe_actions
from workers.planning.learning import (
    SessionEstimate,
    hold_or_act,
    hypotheses,
    informative_action,
    learn,
    step_observations,
)
from workers.planning.model import load_planning_model
from workers.planning.simsystem import SimulatedRope


@pytest.fixture(scope="module")
def model():
    """The planning model the sessions use (the neural one as shipped)."""
    return load_planning_model("auto")[0]


def test_step_observations_pair_each_executed_action_with_its_shapes():
    s = [np.full((16, 2), float(k)) for k in range(4)]
    a = {"edge": 2, "dx": 0.01, "dy": 0.0, "dtheta": 0.1}
    obs = step_observations([(s[0], None), (s[1], a), (s[2], None), (s[3], a)])
    assert len(obs) == 2
    assert obs[0][0][0, 0] == 0 and obs[0][3][0, 0] == 1 and obs[0][1] == 2
    assert obs[1][0][0, 0] == 2 and obs[1][3][0, 0] == 3
    assert np.allclose(obs[1][2], [0.01, 0.0, 0.1])


def test_learn_moves_toward_the_hidden_ratio(model):
    rope = SimulatedRope(0.3, 0.05, 4.0, 1.0, seed=0, noise=0.0005)
    rng = np.random.default_rng(0)
    steps = [(rope.observe(), None)]
    for a in random_probe_actions(3, rng):
        steps.append((rope.execute(a), a))
    start = SessionEstimate.initial(15.0, 0.75, "mid")
    assert (
        not math.isfinite(start.ratio_uncertainty) and start.as_dict()["ratio_uncertainty"] is None
    )
    est = learn(step_observations(steps), length=0.3, mass=0.05, model=model, previous=start)
    hidden = math.log(1.0 / 4.0)
    assert abs(math.log(est.ratio) - hidden) < 0.5 * abs(math.log(start.ratio) - hidden)
    assert est.n_observations == 3 and est.source == "learned"
    assert math.isfinite(est.ratio_uncertainty) and est.ratio_uncertainty > 0
    assert SessionEstimate.from_dict(est.as_dict()) == est
    assert learn([], length=0.3, mass=0.05, model=model, previous=start) is start


def test_informative_actions_separate_the_hypotheses(model):
    shape = SimulatedRope(0.3, 0.05, 5.0, 0.5, noise=0.0).observe()
    ratios = hypotheses(SessionEstimate.initial(15.0, 0.75, "mid"))
    assert len(ratios) == 5 and ratios[0] < ratios[-1]
    action, spread = informative_action(shape, ratios, length=0.3, mass=0.05, model=model)
    assert math.hypot(action["dx"], action["dy"]) <= 0.10 + 1e-12
    # no worse than the median of random probes
    import torch

    from workers.planning.estimation import split_ratio

    def disagreement(a):
        preds = []
        for r in ratios:
            kd, kb = split_ratio(float(r))
            out = model(
                torch.as_tensor(shape, dtype=torch.float32)[None],
                torch.tensor([a["edge"]]),
                torch.tensor([[a["dx"], a["dy"], a["dtheta"]]]),
                torch.tensor([[kd, kb, 0.3, 0.05]]),
            )
            preds.append(out[0].detach().double().numpy())
        P = np.stack(preds)
        return float(np.sqrt(((P - P.mean(0)) ** 2).sum(-1).mean(0)).mean())

    rand = [disagreement(a) for a in random_probe_actions(8, np.random.default_rng(1))]
    assert disagreement(action) >= np.median(rand)
    assert abs(disagreement(action) - spread) < 1e-3


def test_hold_or_act():
    assert hold_or_act(0.001, 0.0, tolerance=0.002, margin=0.0005)[1] == "reached"
    reason, status = hold_or_act(0.02, 0.0198, tolerance=0.002, margin=0.0005)
    assert reason.startswith("hold") and status == "active"
    assert hold_or_act(0.02, 0.01, tolerance=0.002, margin=0.0005) == (None, "active")
