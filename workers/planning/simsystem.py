"""A simulated manipulation system: a rope on the table with hidden parameters, and a camera.

`RopeConfig` says how the rope is simulated and perceived. `MIRROR` is the planning model's
own analytical simulator (`models.simulator`, 10 ms steps, 16 nodes) with Gaussian noise on the
nodes: the system the network learned, so an experiment on it is its own mirror. `APART` is
configured apart from it: 2.5 ms steps and perception by the real pipeline on rendered masks
(the rope drawn 1 cm wide into a 640x480 camera 1 m above the table, then the line-graph
perception of `workers.planning.perception`). As options, the rope can be discretised more
finely (`nodes_per_link` nodes to each of the contract's 15 links, with the same mass, total
damping and continuous bending stiffness) and can rub on the table (`friction`: a regularised
Coulomb friction mu m g v / max(|v|, 1 mm/s) at every node), two terms the learned model has not.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
import torch

from models.shapes import N_NODES
from models.simulator import (
    _BW,
    _PENALTY,
    AXIAL_STIFFNESS,
    DEFAULT_DT,
    MOTION_TIME,
    SETTLE_TIME,
    _forces_and_band,
    _solve_banded,
    simulate,
)
from workers.planning.actions import validate_action

GRAVITY = 9.81  # m/s^2
FRICTION_V_EPS = 1e-3  # m/s: below this speed friction grows like viscous damping (regularised)
ROPE_DIAMETER_M = 0.01  # as the camera draws the rope
CAMERA_HEIGHT_M = 1.0
CAMERA_INTRINSICS = {
    "width": 640,
    "height": 480,
    "fx": 600.0,
    "fy": 600.0,
    "cx": 319.5,
    "cy": 239.5,
}


@dataclass(frozen=True)
class RopeConfig:
    """How the simulated rope moves (time step, nodes per contract link, table friction mu)
    and how the cell sees it (`perception`: "noise" = nodes plus Gaussian `noise` m, "mask" =
    the real pipeline on a rendered mask)."""

    dt: float = DEFAULT_DT
    nodes_per_link: int = 1
    friction: float = 0.0
    perception: str = "noise"
    noise: float = 0.001

    def __post_init__(self) -> None:
        if not (0.0 < self.dt <= 0.1):
            raise ValueError(f"dt: must be in (0, 0.1] s, got {self.dt}")
        if not (1 <= self.nodes_per_link <= 4):
            raise ValueError(f"nodes_per_link: must be 1..4, got {self.nodes_per_link}")
        if not (0.0 <= self.friction <= 2.0):
            raise ValueError(f"friction: must be in [0, 2], got {self.friction}")
        if self.perception not in ("noise", "mask"):
            raise ValueError(f"perception: 'noise' or 'mask', got {self.perception!r}")

    @property
    def n_nodes(self) -> int:
        """Nodes of the simulated rope."""
        return (N_NODES - 1) * self.nodes_per_link + 1

    @property
    def mirror(self) -> bool:
        """Whether the rope moves exactly as the planning model's own simulator does."""
        return self.nodes_per_link == 1 and self.friction == 0.0 and self.dt == DEFAULT_DT

    def as_dict(self) -> dict:
        """JSON-able, for results."""
        return {
            "dt": self.dt,
            "nodes_per_link": self.nodes_per_link,
            "friction": self.friction,
            "perception": self.perception,
            "noise": self.noise if self.perception == "noise" else None,
        }


MIRROR = RopeConfig()
APART = RopeConfig(dt=0.0025, perception="mask")
OPTIONS = {  # named ropes for the CLI and the bench
    "mirror": MIRROR,
    "apart": APART,
    "apart_fine": replace(APART, nodes_per_link=2),
    "apart_friction": replace(APART, friction=0.3),
}


# ------------------------------------------------------------------------------------ motion
def _held(x0: torch.Tensor, lo: torch.Tensor, r: int, motion: torch.Tensor, s: float):
    """Positions (B, r + 1, 2) of the held nodes lo..lo + r at motion fraction s: a rigid
    motion about the midpoint of the grasped contract edge (nodes lo and lo + r)."""
    ar = torch.arange(x0.shape[0])
    idx = lo[:, None] + torch.arange(r + 1)[None]
    p = x0[ar[:, None], idx]
    mid = (x0[ar, lo] + x0[ar, lo + r])[:, None] / 2
    th = s * motion[:, 2]
    c, sn = torch.cos(th)[:, None], torch.sin(th)[:, None]
    rel = p - mid
    rot = torch.stack([c * rel[..., 0] - sn * rel[..., 1], sn * rel[..., 0] + c * rel[..., 1]], -1)
    return mid + s * motion[:, None, :2] + rot


def _project(x: torch.Tensor, l0: torch.Tensor, lo: torch.Tensor | None, r: int) -> torch.Tensor:
    """Inextensibility: keep link directions, set lengths to l0; anchored at the held nodes
    (nodes before them at lo, after them at lo + r) while held, else at the centroid."""
    d = x[:, 1:] - x[:, :-1]
    u = d / torch.linalg.norm(d, dim=-1, keepdim=True).clamp_min(1e-12)
    p = torch.cat([torch.zeros_like(x[:, :1]), torch.cumsum(l0[:, None, None] * u, dim=1)], 1)
    if lo is None:
        return p - p.mean(1, keepdim=True) + x.mean(1, keepdim=True)
    ar = torch.arange(x.shape[0])
    k = torch.arange(x.shape[1])[None]
    anchor = torch.where(k <= lo[:, None], lo[:, None], lo[:, None] + r)
    return p + x[ar[:, None], anchor] - p[ar[:, None], anchor]


def _simulate_apart(x, edge, motion, params, cfg: RopeConfig) -> torch.Tensor:
    """The models.simulator integrator (linearly implicit BDF2, implicit stiff links, held
    nodes by penalty) on a rope of cfg.n_nodes nodes with table friction: (B, N, 2) -> same."""
    r, n = cfg.nodes_per_link, x.shape[1]
    bsz = x.shape[0]
    kd, kb, length, mass = params.unbind(-1)
    kd_n = kd * N_NODES / n  # the same total damping
    kb_n = kb * r  # the same bending stiffness of the continuous rope
    m = (mass / n)[:, None]
    l0 = length / (n - 1)
    lo = r * edge
    held_cols = 2 * lo[:, None] + torch.arange(2 * (r + 1))[None]
    n_motion = max(1, round(MOTION_TIME / cfg.dt))
    n_settle = max(1, round(SETTLE_TIME / cfg.dt))
    ar = torch.arange(bsz)
    x_init, v = x.clone(), torch.zeros_like(x)
    x_prev, v_prev, first = x, v, True
    for step in range(n_motion + n_settle):
        in_motion = step < n_motion
        h_dt = MOTION_TIME / n_motion if in_motion else SETTLE_TIME / n_settle
        first = first or step == n_motion
        if first:
            h, x_hat, v_hat = h_dt, x, v
        else:
            h = 2.0 / 3.0 * h_dt
            x_hat, v_hat = (4.0 * x - x_prev) / 3.0, (4.0 * v - v_prev) / 3.0
        f, band = _forces_and_band(x_hat, AXIAL_STIFFNESS, kb_n, l0)
        band = band * (h * h)
        damp = kd_n[:, None].expand(bsz, 2 * n)
        if cfg.friction > 0:  # lagged, per node: mu m g / max(|v|, eps), implicit like kd
            speed = torch.linalg.norm(v, dim=-1).clamp_min(FRICTION_V_EPS)
            fric = cfg.friction * m * GRAVITY / speed
            damp = damp + fric.repeat_interleave(2, dim=1)
        band[:, :, _BW] += m + h * damp
        rhs = (m[:, :, None] * v_hat + h * f).reshape(bsz, 2 * n)
        if in_motion:
            target = _held(x_init, lo, r, motion, (step + 1) / n_motion)
            idx = lo[:, None] + torch.arange(r + 1)[None]
            vh = ((target - x_hat[ar[:, None], idx]) / h).reshape(bsz, -1)
            pen = _PENALTY * band[:, :, _BW].amax(dim=1, keepdim=True)
            band[:, :, _BW].scatter_add_(1, held_cols, pen.expand(-1, held_cols.shape[1]))
            rhs.scatter_add_(1, held_cols, pen * vh)
        v_new = _solve_banded(band, rhs).reshape(bsz, n, 2)
        x_new = _project(x_hat + h * v_new, l0, lo if in_motion else None, r)
        if in_motion:
            x_new[ar[:, None], idx] = target
        v_new = (x_new - x_hat) / h
        x_prev, v_prev, x, v, first = x, v, x_new, v_new, False
    return x


def step_ropes(
    states: np.ndarray, actions: list[dict], params: np.ndarray, cfg: RopeConfig
) -> np.ndarray:
    """(B, cfg.n_nodes, 2) simulated ropes, B valid actions, (B, 4) hidden [kd, kb, length,
    mass] -> the ropes after the actions (one batch)."""
    acts = [validate_action(a) for a in actions]
    x = torch.as_tensor(states, dtype=torch.float64)
    edge = torch.tensor([a["edge"] for a in acts])
    motion = torch.tensor([[a["dx"], a["dy"], a["dtheta"]] for a in acts], dtype=torch.float64)
    p = torch.as_tensor(params, dtype=torch.float64)
    if cfg.nodes_per_link == 1 and cfg.friction == 0.0:
        return simulate(x, edge, motion, p, dt=cfg.dt).numpy()
    with torch.no_grad():
        return _simulate_apart(x, edge, motion, p, cfg).numpy()


def straight_rope(length: float, cfg: RopeConfig, centre=(0.45, 0.0), angle=0.0) -> np.ndarray:
    """A straight rope of cfg.n_nodes nodes (n, 2) m centred at `centre`, along `angle` rad."""
    s = np.linspace(-0.5, 0.5, cfg.n_nodes) * length
    return np.asarray(centre) + s[:, None] * np.array([np.cos(angle), np.sin(angle)])[None]


# ---------------------------------------------------------------------------------- camera
def camera_above(centre=(0.45, 0.0)) -> dict:
    """The simulated cell's camera: CAMERA_INTRINSICS, looking straight down at `centre` from
    CAMERA_HEIGHT_M; {"intrinsics", "T_robot_camera", "table_z"} as an observation's meta."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [centre[0], centre[1], CAMERA_HEIGHT_M]
    return {"intrinsics": dict(CAMERA_INTRINSICS), "T_robot_camera": T, "table_z": 0.0}


def render_mask(rope: np.ndarray, camera: dict, diameter: float = ROPE_DIAMETER_M) -> np.ndarray:
    """The rope's nodes (n, 2) m as the camera sees it: (H, W) bool, `diameter` m wide."""
    intr, T = camera["intrinsics"], np.asarray(camera["T_robot_camera"])
    t = np.linspace(0, len(rope) - 1, 8 * (len(rope) - 1) + 1)
    dense = np.stack([np.interp(t, np.arange(len(rope)), rope[:, k]) for k in (0, 1)], 1)
    pc = (np.column_stack([dense, np.full(len(dense), camera["table_z"])]) - T[:3, 3]) @ T[:3, :3]
    uv = pc[:, :2] / pc[:, 2:] * [intr["fx"], intr["fy"]] + [intr["cx"], intr["cy"]]
    width = max(1, round(diameter * intr["fx"] / abs(pc[:, 2]).mean()))
    mask = np.zeros((intr["height"], intr["width"]), np.uint8)
    cv2.polylines(mask, [np.round(uv * 4).astype(np.int32)], False, 255, thickness=width, shift=2)
    return mask > 0


def perceive_rope(
    rope: np.ndarray, cfg: RopeConfig, rng: np.random.Generator, *, camera: dict,
    previous: np.ndarray | None,
) -> np.ndarray:  # fmt: skip
    """What the cell sees of the rope (n, 2) m: its 16 nodes (16, 2) m, through cfg.perception.
    "mask" takes the longest DLO the line-graph perception finds, node 0 nearest `previous`'s."""
    if cfg.perception == "noise":
        true16 = rope[:: cfg.nodes_per_link]
        return true16 + rng.normal(0.0, cfg.noise, true16.shape)
    from workers.planning.perception import perceive_mask

    seen = perceive_mask(
        render_mask(rope, camera),
        intrinsics=camera["intrinsics"],
        T_robot_camera=camera["T_robot_camera"],
        table_z=camera["table_z"],
        previous=previous,
    )
    return np.asarray(seen.shape, dtype=np.float64)


class SimulatedRope:
    """A rope on the table with hidden kd, kb, simulated as `config` says (default: the
    planning model's own simulator with `noise` m Gaussian node noise); `state` is its true 16
    contract nodes (16, 2) m, `observe()` what the camera sees."""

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
        config: RopeConfig | None = None,
    ) -> None:
        """Straight rope of `length` m centred at `centre`, along `angle` rad."""
        if not (1.0 <= kd <= 30.0) or not (0.05 <= kb <= 1.5):
            raise ValueError("kd/kb: outside the model's valid range")
        self.length, self.mass, self.kd, self.kb = float(length), float(mass), float(kd), float(kb)
        self.config = config if config is not None else replace(MIRROR, noise=float(noise))
        self.noise = self.config.noise
        self.rng = np.random.default_rng(seed)
        self._centre, self._angle = centre, angle
        self.camera = camera_above(centre)
        self.executed = 0
        self.reset()

    def reset(self) -> None:
        """Put the rope back straight at its starting place."""
        self.rope = straight_rope(self.length, self.config, self._centre, self._angle)
        self._seen = self.state.copy()  # the cell knows where it laid the rope

    @property
    def state(self) -> np.ndarray:
        """The true 16 contract nodes (16, 2) m."""
        return self.rope[:: self.config.nodes_per_link]

    @property
    def params(self) -> np.ndarray:
        """Hidden (4,) [kd, kb, length, mass]."""
        return np.array([self.kd, self.kb, self.length, self.mass])

    def observe(self) -> np.ndarray:
        """The perceived shape (16, 2) m (see `perceive_rope`)."""
        self._seen = perceive_rope(
            self.rope, self.config, self.rng, camera=self.camera, previous=self._seen
        )
        return self._seen

    def execute(self, action: dict) -> np.ndarray:
        """Run a valid action on the true rope; returns observe()."""
        self.rope = step_ropes(self.rope[None], [action], self.params[None], self.config)[0]
        self.executed += 1
        return self.observe()
