"""Fast motion search through the shipped dynamics network (models.dynamics.DynamicsNet).

During a best-action search the start shape, the grasped edge, the parameters and the target are
fixed per candidate and only the motion (dx, dy, dtheta) changes. `NeuralSearch.prepare` folds
everything that does not depend on the motion into per-candidate constants (canonical frame, the
shape and parameter blocks, the shape half of the fusion layer, and the first action layer as an
affine function of dx, dy, cos dtheta, sin dtheta, dtheta), and expresses the target in the
network's output frame, so one optimisation step is 5 small matrix products forward and 5 back,
with a hand-written backward pass (no autograd graph). `NeuralSearch.check` compares the folded
network with the network itself; callers fall back to autograd when it does not match (another
architecture).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from models.dynamics import SCALE
from models.shapes import MAX_DISPLACEMENT, MAX_ROTATION, N_NODES, canonical_frame


@dataclass
class SearchContext:
    """Per-candidate constants (B candidates): first layer terms, fusion constant, target."""

    C: torch.Tensor  # (B, H) first action layer at zero motion (bias included)
    A: torch.Tensor  # (B, H) coefficient of (cos dtheta - 1)
    P: torch.Tensor  # (B, H) coefficient of sin dtheta
    G: torch.Tensor  # (B, H, 2) coefficient of the world displacement (dx, dy) m
    F: torch.Tensor  # (B, H) shape half of the fusion layer (bias included)
    gain: torch.Tensor  # (B, H) 1 + parameter block
    t: torch.Tensor  # (B, 2N) target displacement in the output frame (decimetres)

    def select(self, idx: torch.Tensor) -> SearchContext:
        """The constants of candidates idx (K,) -> SearchContext of K candidates."""
        return SearchContext(
            **{k: getattr(self, k)[idx] for k in ("C", "A", "P", "G", "F", "gain", "t")}
        )


class NeuralSearch:
    """The dynamics net folded for motion search: prepare constants, then loss + gradient."""

    def __init__(self, net: nn.Module) -> None:
        """Take the weights of a models.dynamics.DynamicsNet (raises if the layout differs)."""
        from models.dynamics import normalise_params

        self.net = net
        self._normalise = normalise_params
        n = int(net.n_nodes)
        self.n = n
        a0, a1 = net.action_block[0], net.action_block[2]
        if not (isinstance(a0, nn.Linear) and a0.in_features == (n - 1) + 3 + 2 * n + 4):
            raise ValueError("net: unexpected action block layout")
        lin = [m for m in net.pred_block if isinstance(m, nn.Linear)]
        if len(lin) != 3 or len(net.fuse) != 2 or len(net.action_block) != 4:
            raise ValueError("net: unexpected block layout")
        h = a1.out_features
        self.h = h
        W1 = a0.weight.detach()
        self.Wr = W1[:, n + 2 : n + 2 + 2 * n].reshape(h, n, 2)  # rigid-motion columns
        self.Wd = W1[:, n - 1 : n + 1] + self.Wr.sum(1)  # displacement (direct + rigid shift)
        self.wth = W1[:, n + 1] / MAX_ROTATION
        self.W2, self.b2 = a1.weight.detach(), a1.bias.detach()
        f = net.fuse[0]
        fw = f.weight.detach()
        self.Wfs, self.Wfa, self.bf = fw[:, :h], fw[:, h:], f.bias.detach()
        (self.Wp0, self.bp0), (self.Wp1, self.bp1), (self.Wp2, self.bp2) = (
            (m.weight.detach(), m.bias.detach()) for m in lin
        )

    @torch.no_grad()
    def prepare(
        self, shape: torch.Tensor, edge: torch.Tensor, params: torch.Tensor, target: torch.Tensor
    ) -> SearchContext:
        """shape (B,16,2) m, edge (B,), params (B,4), target (B,16,2) m -> SearchContext."""
        net, n = self.net, self.n
        dtype = self.W2.dtype
        x = shape.to(dtype)
        tg = target.to(dtype)
        bsz = x.shape[0]
        centroid, rot, flipped = canonical_frame(x, edge)
        fl = flipped[:, None, None]
        xs = torch.where(fl, x.flip(1), x)
        ts = torch.where(fl, tg.flip(1), tg)
        e = torch.where(flipped, (n - 2) - edge, edge)
        q = torch.einsum("bij,bnj->bni", rot, xs - centroid[:, None]) / SCALE
        ar = torch.arange(bsz)
        pa, pb = q[ar, e], q[ar, e + 1]
        mid = 0.5 * (pa + pb)
        link = pb - pa
        link = link / link.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        rel = q - mid[:, None]
        perp = torch.stack([-rel[..., 1], rel[..., 0]], -1)
        onehot = torch.nn.functional.one_hot(e, n - 1).to(dtype)
        act0 = torch.cat([onehot, torch.zeros(bsz, 3 + 2 * n, dtype=dtype), mid, link], dim=-1)
        C = net.action_block[0](act0)
        A = torch.einsum("hnk,bnk->bh", self.Wr, rel)
        P = torch.einsum("hnk,bnk->bh", self.Wr, perp)
        G = torch.einsum("hk,bkj->bhj", self.Wd, rot) / SCALE
        hs = net.shape_block(q.reshape(bsz, -1))
        F = torch.addmm(self.bf, hs, self.Wfs.T)
        gain = 1.0 + net.param_block(self._normalise(params.to(dtype)))
        t = torch.einsum("bij,bnj->bni", rot, ts - xs) / SCALE
        return SearchContext(C=C, A=A, P=P, G=G, F=F, gain=gain, t=t.reshape(bsz, -1))

    def output(self, ctx: SearchContext, motion: torch.Tensor):
        """motion (B,3) -> network output (B,2N) and the activations the backward pass needs."""
        th = motion[:, 2:3]
        c, s = torch.cos(th), torch.sin(th)
        pre1 = (
            ctx.C
            + (c - 1.0) * ctx.A
            + s * ctx.P
            + ctx.G[..., 0] * motion[:, 0:1]
            + ctx.G[..., 1] * motion[:, 1:2]
            + self.wth * th
        )
        h1 = torch.relu(pre1)
        h2 = torch.relu(torch.addmm(self.b2, h1, self.W2.T))
        z0 = torch.relu(torch.addmm(ctx.F, h2, self.Wfa.T))
        z = z0 * ctx.gain
        h4 = torch.relu(torch.addmm(self.bp0, z, self.Wp0.T))
        h5 = torch.relu(torch.addmm(self.bp1, h4, self.Wp1.T))
        out = torch.addmm(self.bp2, h5, self.Wp2.T)
        return out, (c, s, h1, h2, z0, h4, h5)

    def error(self, ctx: SearchContext, out: torch.Tensor) -> torch.Tensor:
        """Network output (B,2N) -> mean node distance to the target (B,) m."""
        res = (out - ctx.t).view(out.shape[0], self.n, 2)
        return SCALE * res.norm(dim=-1).mean(-1)

    def loss_grad(self, ctx: SearchContext, motion: torch.Tensor, *, squared: bool = False):
        """motion (B,3) -> (mean node distance (B,) m, d loss / d motion (B,3)).

        The loss is the mean node distance (squared=False) or the mean squared distance (m^2).
        """
        out, (c, s, h1, h2, z0, h4, h5) = self.output(ctx, motion)
        bsz = out.shape[0]
        res = (out - ctx.t).view(bsz, self.n, 2)
        dist = res.norm(dim=-1)  # (B, n) decimetres
        err = SCALE * dist.mean(-1)
        if squared:
            g = res * (2.0 * SCALE * SCALE / self.n)
        else:
            g = res * (SCALE / self.n) / dist.clamp_min(1e-4)[..., None]
        g = g.reshape(bsz, -1)
        g = (g @ self.Wp2) * (h5 > 0)
        g = (g @ self.Wp1) * (h4 > 0)
        g = (g @ self.Wp0) * ctx.gain * (z0 > 0)
        g = (g @ self.Wfa) * (h2 > 0)
        g1 = (g @ self.W2) * (h1 > 0)
        gx = (g1 * ctx.G[..., 0]).sum(1)
        gy = (g1 * ctx.G[..., 1]).sum(1)
        gth = (g1 * (self.wth - s * ctx.A + c * ctx.P)).sum(1)
        return err, torch.stack([gx, gy, gth], 1)

    @torch.no_grad()
    def check(self, *, tol: float = 1e-4) -> bool:
        """True when the folded net reproduces the net (outputs and gradients) on a test case."""
        g = torch.Generator().manual_seed(1)
        B = 6
        x = torch.zeros(B, N_NODES, 2)
        x[..., 0] = torch.linspace(0.3, 0.7, N_NODES)
        x[..., 1] = 0.03 * torch.sin(torch.linspace(0, 3, N_NODES))
        edge = torch.tensor([0, 3, 7, 8, 11, 14])
        params = torch.tensor([[8.0, 0.3, 0.4, 0.05]]).expand(B, 4)
        tgt = x + 0.02 * torch.randn(B, N_NODES, 2, generator=g)
        mot = torch.rand(B, 3, generator=g) * 2 - 1
        mot = mot * torch.tensor([0.07, 0.07, 0.7])
        ctx = self.prepare(x, edge, params, tgt)
        err, grad = self.loss_grad(ctx, mot)
        with torch.enable_grad():
            m = mot.clone().requires_grad_(True)
            pred = self.net(x, edge, m, params)
            ref = (pred - tgt).norm(dim=-1).mean(-1)
            ref.sum().backward()
        ok = torch.allclose(err, ref, atol=tol) and torch.allclose(
            grad, m.grad, atol=1e-3, rtol=1e-2
        )
        return bool(ok)


def project(u: torch.Tensor) -> torch.Tensor:
    """Normalised motion (B,3) [dx/0.1, dy/0.1, dtheta/(pi/4)] -> the same inside the valid set."""
    n = u[:, :2].norm(dim=1, keepdim=True)
    xy = u[:, :2] * torch.clamp(1.0 / n.clamp_min(1e-12), max=1.0)
    return torch.cat([xy, u[:, 2:3].clamp(-1.0, 1.0)], 1)


UNIT = torch.tensor([MAX_DISPLACEMENT, MAX_DISPLACEMENT, MAX_ROTATION])


def adam_search(
    fs: NeuralSearch,
    ctx: SearchContext,
    u0: torch.Tensor,
    *,
    steps: int,
    lr: float,
    group: int = 1,
    tol: float = 5e-5,
    halve: tuple[float, float] = (0.1, 0.25),
) -> tuple[torch.Tensor, torch.Tensor]:
    """Projected Adam from normalised starts u0 (B,3) -> best valid motion seen (B,3) m/rad, error.

    The learning rate decays by a cosine to a tenth; every iterate is projected onto the valid set
    (|(dx, dy)| <= 0.10 m, |dtheta| <= pi/4), and the best iterate per candidate is kept. Rows
    come in consecutive groups of `group` restarts of one search: after a fraction halve[0] of the
    steps only the better half of each group goes on, after halve[1] only the best one (successive
    halving; the others keep their best iterate so far). The search stops early once the mean
    best error of the searches still running improved by less than `tol` m over 10 steps.
    """
    unit = UNIT.to(u0.dtype)
    B = u0.shape[0]
    if group < 1 or B % group:
        raise ValueError("group: must divide the number of rows")
    u = project(u0)
    m = torch.zeros_like(u)
    v = torch.zeros_like(u)
    b1, b2, eps = 0.9, 0.999, 1e-8
    best_u = u.clone()
    best_e = torch.full((B,), math.inf, dtype=u.dtype)
    alive = torch.arange(B)
    c = ctx
    keep_at = {}
    if group > 1 and steps >= 5:
        keep_at[max(1, int(steps * halve[0]))] = max(1, group // 2)
        keep_at[max(2, int(steps * halve[1]))] = 1
    width = group
    last = math.inf
    for k in range(steps):
        if k and k % 10 == 0:  # converged: the mean best error improved < tol over 10 steps
            cur = float(best_e[alive].mean())
            if last - cur < tol:
                break
            last = cur
        if k in keep_at and keep_at[k] < width:
            new = keep_at[k]
            be = best_e[alive].view(-1, width)
            order = be.argsort(dim=1)[:, :new]  # best `new` of every group
            sel = (order + torch.arange(be.shape[0])[:, None] * width).reshape(-1)
            alive, u, m, v = alive[sel], u[sel], m[sel], v[sel]
            c = ctx.select(alive)
            width = new
        err, g = fs.loss_grad(c, u * unit)
        better = err < best_e[alive]
        best_e[alive] = torch.where(better, err, best_e[alive])
        best_u[alive] = torch.where(better[:, None], u, best_u[alive])
        g = g * unit
        m.mul_(b1).add_(g, alpha=1 - b1)
        v.mul_(b2).addcmul_(g, g, value=1 - b2)
        a = lr * (0.55 + 0.45 * math.cos(math.pi * k / max(1, steps))) / (1 - b1 ** (k + 1))
        u = project(u - a * m / ((v / (1 - b2 ** (k + 1))).sqrt() + eps))
    out, _ = fs.output(c, u * unit)
    err = fs.error(c, out)
    better = err < best_e[alive]
    best_e[alive] = torch.where(better, err, best_e[alive])
    best_u[alive] = torch.where(better[:, None], u, best_u[alive])
    return best_u * unit, best_e
