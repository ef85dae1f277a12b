"""A simulated manipulation system.

The analytical rope with hidden parameters and noisy perception.
"""

from __future__ import annotations

import numpy as np
import torch

from models.shapes import N_NODES
from workers.planning.actions import validate_action


class SimulatedRope:
    """A rope on the table with hidden kd, kb; `observe()` adds gaussian node noise (m)."""

    def __init__(
        self,
        length: float,
        mass: float,
        kd: float,
        kb: float,
        *,
        seed: int = 0,
        noise: float = 0.001,
        centre: tuple[float, float] = (0.45, 0.0),
        angle: float = 0.0,
    ) -> None:
        """Straight rope of `length` m centred at `centre`, along `angle` rad."""
        if not (1.0 <= kd <= 30.0) or not (0.05 <= kb <= 1.5):
            raise ValueError("kd/kb: outside the model's valid range")
        self.length, self.mass, self.kd, self.kb = float(length), float(mass), float(kd), float(kb)
        self.noise = float(noise)
        self.rng = np.random.default_rng(seed)
        self._centre, self._angle = centre, angle
        self.executed = 0
        self.reset()

    def reset(self) -> None:
        """Put the rope back straight at its starting place."""
        s = np.linspace(-0.5, 0.5, N_NODES) * self.length
        d = np.array([np.cos(self._angle), np.sin(self._angle)])
        self.state = np.asarray(self._centre) + s[:, None] * d[None]

    @property
    def params(self) -> np.ndarray:
        """Hidden (4,) [kd, kb, length, mass]."""
        return np.array([self.kd, self.kb, self.length, self.mass])

    def observe(self) -> np.ndarray:
        """The perceived shape: (16, 2) m true nodes plus gaussian noise."""
        return self.state + self.rng.normal(0.0, self.noise, self.state.shape)

    def execute(self, action: dict) -> np.ndarray:
        """Run a valid action on the true rope with the analytical model; returns observe()."""
        from models.simulator import simulate

        a = validate_action(action)
        out = simulate(
            torch.as_tensor(self.state, dtype=torch.float64)[None],
            torch.tensor([a["edge"]]),
            torch.tensor([[a["dx"], a["dy"], a["dtheta"]]], dtype=torch.float64),
            torch.as_tensor(self.params, dtype=torch.float64)[None],
        )
        self.state = out[0].numpy()
        self.executed += 1
        return self.observe()
