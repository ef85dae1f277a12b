"""Binary mask -> DLO line graphs (RT-DLO-like skeleton graph, mBEST-like crossing resolution).

Pipeline: mask -> Zhang-Suen thinning (vectorised numpy) -> skeleton pixel graph (junction regions
and segments) -> spur pruning -> junction regions joined by short segments merged into crossing
clusters -> at every cluster the branches are paired by minimal bending (the pair whose directions
continue most straightly) -> chains walked end to end (two ends left over at neighbouring
crossings joined where they continue each other) -> one dense ordered polyline per DLO with its
pixel width -> back-projection onto the table plane z = table_z (robot frame) -> 16 nodes.
One instance label map per mask (a crossing's pixels to the DLO on top where a photo is
given): `workers.planning.instances`.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from models.polylines import arc_length, resample_by_count
from models.shapes import N_NODES
from workers.labeling.geometry import Intrinsics, as_intrinsics, as_transform

# Tuning, in units of the DLO pixel width (measured on the mask).
SPUR_WIDTHS = 1.2  # an end branch shorter than this at a junction is a thinning artefact
MERGE_WIDTHS = 3.0  # junctions joined by a segment shorter than this form one crossing
DIR_NEAR_WIDTHS = 0.5  # branch direction measured from this far along the branch ...
DIR_FAR_WIDTHS = 2.5  # ... to this far
MIN_CHAIN_WIDTHS = 2.0  # chains shorter than this are noise
JOIN_GAP_WIDTHS = 3.0  # chain ends closer than this (a crossing left unpaired) may be joined ...
JOIN_MAX_BEND = math.radians(45)  # ... when one continues the other within this angle
JOIN_OPEN_GAP_WIDTHS = 6.0  # two chain ends that are no skeleton tips: this far apart ...
JOIN_OPEN_MAX_BEND = math.radians(75)  # ... and within this angle
TIP_NEAR_PX = 3.0  # a chain end this close to a skeleton free end is a DLO end
# more branches than this at one crossing is not DLOs (mBEST's masks: 8 at most); a noise
# mask's one cluster of thousands made the pairing run for minutes
MAX_CROSSING_BRANCHES = 32
# more separate pieces of line than this is not DLOs either (mBEST's masks: 5 at most): the
# joining of their ends grows with the cube of their number
MAX_LINE_PIECES = 200
# the most foreground pixels thinned at full resolution (the thinning's time grows with them);
# a mask of more is read coarser. Figures: docs/MEASUREMENTS.md, "2026-12-25, last"
MAX_THINNED_PX = 4_000_000


# ----------------------------------------------------------------------------- camera helpers


def backproject_to_plane(
    uv_px: np.ndarray,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    table_z: float = 0.0,
) -> np.ndarray:
    """(N, 2) px distorted -> (N, 3) m robot.

    The ray through the undistorted pixel meets z = table_z.
    """
    intr = as_intrinsics(intrinsics)
    K, dist = intr.K, intr.dist
    T = as_transform(T_robot_camera, name="T_robot_camera")
    uv = np.asarray(uv_px, dtype=np.float64).reshape(-1, 2)
    if uv.shape[0] == 0:
        return np.zeros((0, 3))
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    rays_c = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    rays = rays_c @ T[:3, :3].T
    origin = T[:3, 3]
    dz = rays[:, 2]
    if np.any(np.abs(dz) < 1e-12):
        raise ValueError("uv_px: a ray is parallel to the table plane")
    s = (float(table_z) - origin[2]) / dz
    if np.any(s <= 0):
        raise ValueError("uv_px: a ray meets the table plane behind the camera")
    return origin + s[:, None] * rays


# ----------------------------------------------------------------------------- polylines


def _smooth(P: np.ndarray, win: int) -> np.ndarray:
    """Moving-average smoothing of an (M, 2) polyline, ends kept (window shrinks near ends)."""
    M = P.shape[0]
    h = max(0, win // 2)
    if M < 3 or h == 0:
        return P.copy()
    c = np.concatenate([np.zeros((1, P.shape[1])), np.cumsum(P, axis=0)])
    idx = np.arange(M)
    hh = np.minimum(h, np.minimum(idx, M - 1 - idx))
    lo, hi = idx - hh, idx + hh + 1
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def _densify(P: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Insert points so that consecutive points of (M, 2) are at most `step` apart."""
    P = np.asarray(P, dtype=np.float64)
    if P.shape[0] < 2:
        return P.copy()
    seg = np.diff(P, axis=0)
    k = np.maximum(1, np.ceil(np.linalg.norm(seg, axis=1) / step).astype(np.int64))
    which = np.repeat(np.arange(k.size), k)
    # the j-th of segment i's k_i new points sits at (j + 1) / k_i along it
    j = np.arange(which.size) - np.repeat(np.cumsum(k) - k, k)
    t = ((j + 1) / k[which])[:, None]
    return np.concatenate([P[:1], P[which] + t * seg[which]], axis=0)


# ----------------------------------------------------------------------------- skeleton


def _zhang_suen_luts() -> tuple[np.ndarray, np.ndarray]:
    """The two Zhang-Suen sub-iterations as (256,) uint8 look-up tables over the 8-neighbour code
    (bit i set where neighbour p(i+2) is: p2 north, then clockwise to p9 north-west)."""
    codes = np.arange(256)
    bits = [(codes >> i) & 1 for i in range(8)]
    p2, _, p4, _, p6, _, p8, _ = bits
    n_set = sum(bits)
    ring = [*bits, bits[0]]
    transitions = sum(((ring[i] == 0) & (ring[i + 1] == 1)).astype(np.int64) for i in range(8))
    base = (n_set >= 2) & (n_set <= 6) & (transitions == 1)
    first = ((p2 & p4 & p6) == 0) & ((p4 & p6 & p8) == 0)
    second = ((p2 & p4 & p8) == 0) & ((p2 & p6 & p8) == 0)
    return (base & first).astype(np.uint8), (base & second).astype(np.uint8)


_ZS_LUTS = _zhang_suen_luts()
# correlation weights: the code of a pixel is the sum of the weights of its set neighbours
_ZS_CODE = np.array([[128, 1, 2], [64, 0, 4], [32, 16, 8]], dtype=np.float32)


def zhang_suen_thinning(mask: np.ndarray) -> np.ndarray:
    """(H, W) bool -> (H, W) bool one-pixel skeleton (Zhang-Suen).

    Each sub-iteration looks only at the pixels that can change: the border pixels (a
    background 8-neighbour) at the start, then those kept and the neighbours of those removed.
    """
    m = np.asarray(mask).astype(bool).view(np.uint8)
    H, W = m.shape
    out = np.zeros((H, W), dtype=bool)
    x0, y0, bw, bh = cv2.boundingRect(m)
    if bw == 0 or bh == 0:
        return out
    y1, x1 = y0 + bh, x0 + bw
    img = np.zeros((bh + 2, bw + 2), dtype=np.uint8)
    img[1:-1, 1:-1] = m[y0:y1, x0:x1]
    Wp = img.shape[1]
    # p2..p9 (north, then clockwise) as flat offsets; bit i of the code is p(i+2)
    offs = np.array([-Wp, -Wp + 1, 1, Wp + 1, Wp, Wp - 1, -1, -Wp - 1], dtype=np.int64)
    inner = cv2.erode(img, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=0)
    flat = img.ravel()
    cand = np.flatnonzero((img - inner).ravel())
    pos = np.zeros(flat.size, dtype=np.int64)
    idle = 0
    step = 0
    while idle < 2 and cand.size:
        lut = _ZS_LUTS[step % 2]
        step += 1
        code = flat[cand + offs[0]]
        for k in range(1, 8):
            code |= flat[cand + offs[k]] << k
        rm = lut[code].astype(bool)
        if not rm.any():
            idle += 1
            continue
        idle = 0
        gone = cand[rm]
        flat[gone] = 0
        # the candidates kept, and the foreground neighbours of the pixels removed
        nxt = np.concatenate([cand[~rm], (gone[:, None] + offs[None, :]).ravel()])
        nxt = nxt[flat[nxt] == 1]
        # dedupe without a sort: each index keeps the last of its occurrences
        order = np.arange(nxt.size)
        pos[nxt] = order
        cand = nxt[pos[nxt] == order]
    out[y0:y1, x0:x1] = img[1:-1, 1:-1].astype(bool)
    return out


@dataclass
class _Seg:
    px: np.ndarray  # (L, 2) int (row, col), ordered
    a: int  # node at px[0]
    b: int  # node at px[-1]
    alive: bool = True

    @property
    def length(self) -> float:
        """Arc length in px."""
        return arc_length(self.px.astype(np.float64)) + 1.0


@dataclass
class _Graph:
    segs: list[_Seg]
    node_is_junction: list[bool]
    node_center: list[np.ndarray]  # (row, col)
    junction_pixels: dict[int, np.ndarray] = field(default_factory=dict)


# 4-neighbours first: a walk that prefers them keeps thinning staircases in order
_NB8_WALK = [(-1, 0), (0, -1), (0, 1), (1, 0), (-1, -1), (-1, 1), (1, -1), (1, 1)]


def _walk_paths(nb: np.ndarray, members: np.ndarray) -> list[list[int]]:
    """Paths and cycles of pixels (each <= 2 neighbours apart from staircase corners) ->
    their pixel indices in order, each path walked from an end (a cycle from its first pixel).

    nb (N, 8): each pixel's neighbours among the members (-1 none), 4-neighbours first;
    members (M,): the pixel indices to walk."""
    deg = (nb[members] >= 0).sum(axis=1)
    # a path pixel has <= 2 neighbours, one of them where the walk came from: keep two columns
    # (the neighbours, -1 after them) to make the Python lists 4x smaller
    nbl = np.sort(nb, axis=1)[:, :-3:-1].tolist()
    seen = bytearray(nb.shape[0])
    out: list[list[int]] = []
    # ends first (paths), then whatever is left (cycles)
    for start in [*members[deg <= 1].tolist(), *members.tolist()]:
        if seen[start]:
            continue
        cur = start
        seen[cur] = 1
        path = [cur]
        while True:
            for j in nbl[cur]:
                if j >= 0 and not seen[j]:
                    break
            else:
                break
            cur = j
            seen[cur] = 1
            path.append(cur)
        out.append(path)
    return out


def _build_graph(skel: np.ndarray) -> _Graph:
    """Skeleton -> junction regions (nodes), free ends (nodes) and segments (edges).

    Works on the skeleton's pixel list (a few thousand), never on the whole image: a junction
    pixel has >= 3 skeleton 8-neighbours, junction regions are their 8-connected groups."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    H, W = skel.shape
    node_is_junction: list[bool] = []
    node_center: list[np.ndarray] = []
    jp: dict[int, np.ndarray] = {}
    segs: list[_Seg] = []
    found = cv2.findNonZero(np.asarray(skel).astype(np.uint8))
    if found is None:
        return _Graph(segs, node_is_junction, node_center, jp)
    pix = found.reshape(-1, 2)[:, ::-1].astype(np.int64)  # (row, col), row-major order
    n = pix.shape[0]
    idx = np.zeros((H + 2, W + 2), dtype=np.int32)  # 1-based skeleton index, 0 none
    r, c = pix[:, 0] + 1, pix[:, 1] + 1
    idx[r, c] = np.arange(1, n + 1, dtype=np.int32)
    nb = np.stack([idx[r + dr, c + dc] for dr, dc in _NB8_WALK], axis=1).astype(np.int64) - 1
    has = nb >= 0
    isj = has.sum(axis=1) >= 3
    jlab = np.full(n, -1, dtype=np.int64)
    jid = np.flatnonzero(isj)
    if jid.size:
        src_, k_ = np.nonzero(has[jid] & isj[np.where(has[jid], nb[jid], 0)])
        u = jid[src_]
        v = nb[u, k_]
        local = np.full(n, -1, dtype=np.int64)
        local[jid] = np.arange(jid.size)
        adj = coo_matrix((np.ones(u.size), (local[u], local[v])), shape=(jid.size, jid.size))
        nj, lab = connected_components(adj, directed=False)
        jlab[jid] = lab
        o = np.argsort(lab, kind="stable")
        splits = np.searchsorted(lab[o], np.arange(nj + 1))
        for k in range(nj):
            p = pix[jid[o[splits[k] : splits[k + 1]]]]
            jp[k] = p
            node_is_junction.append(True)
            node_center.append(p.mean(axis=0))
    seg_members = np.flatnonzero(~isj)
    if seg_members.size == 0:
        return _Graph(segs, node_is_junction, node_center, jp)
    nbs = np.where(has & ~isj[np.where(has, nb, 0)], nb, -1)
    nbj = np.where(has, jlab[np.where(has, nb, 0)], -1)  # junction label per neighbour

    def adj_junctions(p: int) -> list[int]:
        out: list[int] = []
        for lab_ in nbj[p].tolist():
            if lab_ >= 0 and lab_ not in out:
                out.append(lab_)
        return out

    for path in _walk_paths(nbs, seg_members):
        ja, jb = adj_junctions(path[0]), adj_junctions(path[-1])
        a: int | None
        b: int | None
        if len(path) == 1:
            a = ja[0] if ja else None
            b = ja[1] if len(ja) > 1 else None
        else:
            a = ja[0] if ja else None
            b = jb[0] if jb else None
        px = pix[path]
        if a is None:
            node_is_junction.append(False)
            node_center.append(px[0].astype(np.float64))
            a = len(node_is_junction) - 1
        if b is None:
            node_is_junction.append(False)
            node_center.append(px[-1].astype(np.float64))
            b = len(node_is_junction) - 1
        segs.append(_Seg(px=px, a=a, b=b))
    # junction regions with no segment at all (isolated blobs) are dropped implicitly.
    return _Graph(
        segs=segs, node_is_junction=node_is_junction, node_center=node_center, junction_pixels=jp
    )


def _degree(g: _Graph) -> np.ndarray:
    """Number of live segment ends at each node."""
    deg = np.zeros(len(g.node_is_junction), dtype=np.int32)
    for s in g.segs:
        if s.alive:
            deg[s.a] += 1
            deg[s.b] += 1
    return deg


def _prune_spurs(g: _Graph, spur_px: float) -> None:
    """Remove short end branches at junctions (keep at least 2 branches at each junction)."""
    for _ in range(4):
        deg = _degree(g)
        changed = False
        cands: dict[int, list[tuple[float, int]]] = {}
        for i, s in enumerate(g.segs):
            if not s.alive:
                continue
            ja, jb = g.node_is_junction[s.a], g.node_is_junction[s.b]
            if ja == jb:
                if not ja and s.length < spur_px:  # isolated speck
                    s.alive = False
                    changed = True
                continue
            j = s.a if ja else s.b
            if s.length < spur_px:
                cands.setdefault(j, []).append((s.length, i))
        for j, lst in cands.items():
            lst.sort()
            for _, i in lst:
                if deg[j] <= 2:
                    break
                g.segs[i].alive = False
                deg[j] -= 1
                changed = True
        if not changed:
            break


def _contract_pass_through(g: _Graph) -> None:
    """Join the two segments at every junction region with exactly 2 branches
    (thinning staircases)."""
    ends: dict[int, list[tuple[int, int]]] = {}
    for i, s in enumerate(g.segs):
        if s.alive:
            ends.setdefault(s.a, []).append((i, 0))
            ends.setdefault(s.b, []).append((i, 1))
    for j in list(ends):
        lst = ends[j]
        if not g.node_is_junction[j] or len(lst) != 2 or lst[0][0] == lst[1][0]:
            continue
        (i1, s1), (i2, s2) = lst
        a, b = g.segs[i1], g.segs[i2]
        pa = a.px if s1 == 1 else a.px[::-1]  # ends at j
        pb = b.px if s2 == 0 else b.px[::-1]  # starts at j
        na = a.a if s1 == 1 else a.b
        nb = b.b if s2 == 0 else b.a
        c = np.round(g.node_center[j]).astype(pa.dtype)[None]
        a.px = np.concatenate([pa, c, pb], axis=0)
        a.a, a.b = na, nb
        b.alive = False
        g.node_is_junction[j] = False  # consumed
        del ends[j]
        for n in {na, nb}:
            ends[n] = [e for e in ends[n] if e[0] not in (i1, i2)]
        ends[na].append((i1, 0))
        ends[nb].append((i1, 1))


def _branch_dir(px: np.ndarray, near: float, far: float) -> np.ndarray:
    """Unit direction (row, col) pointing away from px[0] along an ordered pixel list."""
    P = px.astype(np.float64)
    d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
    total = d[-1]
    if total < 1e-9:
        return np.zeros(2)
    far_ = min(far, total)
    near_ = min(near, 0.3 * far_)
    p0 = np.array([np.interp(near_, d, P[:, 0]), np.interp(near_, d, P[:, 1])])
    p1 = np.array([np.interp(far_, d, P[:, 0]), np.interp(far_, d, P[:, 1])])
    v = p1 - p0
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.zeros(2)


def _best_pairing(
    dirs: list[np.ndarray], tips: list[np.ndarray], free: list[bool]
) -> list[tuple[int, int]]:
    """Pair branches minimising total bending (angle between d_a and -d_b); floor(k/2) pairs.

    With an odd number of branches one stays unpaired (a DLO end at the junction); leaving a
    branch that leads to a free end unpaired is free, leaving one that leads on costs pi/2.
    """
    k = len(dirs)
    if k < 2:
        return []
    if k == 2:
        return [(0, 1)]

    def cost(a: int, b: int) -> float:
        c = float(np.clip(-np.dot(dirs[a], dirs[b]), -1.0, 1.0))
        ang = math.acos(c)
        # the line joining the two tips should also follow the branch directions
        v = tips[b] - tips[a]
        nv = np.linalg.norm(v)
        if nv > 1e-6:
            v = v / nv
            off = 0.5 * (
                math.acos(float(np.clip(np.dot(-dirs[a], v), -1, 1)))
                + math.acos(float(np.clip(np.dot(dirs[b], v), -1, 1)))
            )
            ang += 0.25 * off
        return ang

    C = np.array([[cost(a, b) if a != b else np.inf for b in range(k)] for a in range(k)])
    best: tuple[float, list[tuple[int, int]]] = (np.inf, [])
    if k <= 8:
        idx = list(range(k))

        def rec(rest: list[int], acc: list[tuple[int, int]], tot: float) -> None:
            nonlocal best
            if tot >= best[0]:
                return
            if len(rest) < 2:
                best = (tot, list(acc))
                return
            a = rest[0]
            if len(rest) % 2 == 1:  # a may stay unpaired (a DLO end at the junction)
                rec(rest[1:], acc, tot + (0.0 if free[a] else math.pi / 2))
            for b in rest[1:]:
                r2 = [x for x in rest[1:] if x != b]
                acc.append((a, b))
                rec(r2, acc, tot + C[a, b])
                acc.pop()

        rec(idx, [], 0.0)
        return best[1]
    pairs = []
    used: set[int] = set()
    for a, b in sorted(itertools.combinations(range(k), 2), key=lambda ab: C[ab]):
        if a not in used and b not in used:
            pairs.append((a, b))
            used |= {a, b}
    return pairs


def _join_chain_ends(
    chains: list[np.ndarray],
    width: float,
    near: float,
    far: float,
    tips: np.ndarray | None = None,
) -> list[np.ndarray]:
    """Join chains (M, 2) (row, col) whose ends meet and continue each other smoothly.

    A shallow crossing can leave both halves of one DLO unpaired at a junction (the pairing saw
    the overlap as one branch); two chain ends within JOIN_GAP_WIDTHS widths whose end tangents
    continue each other within JOIN_MAX_BEND are one DLO. Best (least bending) pairs first.
    An end that is no skeleton tip (tips (T, 2) (row, col): the skeleton's free ends) stopped at
    a crossing whose pairing left it over: where two such open ends face each other, they are
    joined within the looser JOIN_OPEN_GAP_WIDTHS and JOIN_OPEN_MAX_BEND (a DLO that runs
    along another one for a while leaves the crossing at a sharper angle than it came in).
    """
    chains = [c for c in chains if len(c) >= 2]
    if len(chains) > MAX_LINE_PIECES:
        raise ValueError(
            f"mask: its skeleton falls into {len(chains)} pieces of line, more than DLOs make "
            f"(at most {MAX_LINE_PIECES}): is it a DLO mask?"
        )

    def is_open(p: np.ndarray) -> bool:
        if tips is None or len(tips) == 0:
            return False
        return bool(np.min(np.linalg.norm(tips - p, axis=1)) > TIP_NEAR_PX)

    while True:
        ends = []
        for ci, ch in enumerate(chains):
            for side in (0, 1):
                px = ch if side == 0 else ch[::-1]
                # outward tangent
                ends.append((ci, side, px[0], -_branch_dir(px, near, far), is_open(px[0])))
        best = None
        for a in range(len(ends)):
            ca, sa, pa, oa, open_a = ends[a]
            for b in range(a + 1, len(ends)):
                cb, sb, pb, ob, open_b = ends[b]
                if ca == cb or not oa.any() or not ob.any():
                    continue
                both_open = open_a and open_b
                gap = pb - pa
                dist = float(np.linalg.norm(gap))
                if dist > (JOIN_OPEN_GAP_WIDTHS if both_open else JOIN_GAP_WIDTHS) * width:
                    continue
                bend = math.acos(float(np.clip(-np.dot(oa, ob), -1.0, 1.0)))
                if dist > 0.5 * width:  # the gap itself must follow both tangents
                    g = gap / dist
                    bend = max(
                        bend,
                        math.acos(float(np.clip(np.dot(oa, g), -1, 1))),
                        math.acos(float(np.clip(-np.dot(ob, g), -1, 1))),
                    )
                limit = JOIN_OPEN_MAX_BEND if both_open else JOIN_MAX_BEND
                if bend < limit and (best is None or bend < best[0]):
                    best = (bend, ca, sa, cb, sb)
        if best is None:
            return chains
        _, ca, sa, cb, sb = best
        A = chains[ca] if sa == 1 else chains[ca][::-1]  # ends at the joint
        B = chains[cb] if sb == 0 else chains[cb][::-1]  # starts at the joint
        joined = np.concatenate([A, _densify(np.stack([A[-1], B[0]]), 1.0)[1:-1], B], axis=0)
        chains = [c for k, c in enumerate(chains) if k not in (ca, cb)] + [joined]


@dataclass(frozen=True)
class LineGraph:
    """One DLO found in a mask: dense ordered centreline (M, 2) px as (u, v) and its width in px."""

    dense_px: np.ndarray
    width_px: float

    @property
    def length_px(self) -> float:
        """Arc length of the dense polyline in px."""
        return arc_length(self.dense_px)


def _extend_end(P: np.ndarray, mask: np.ndarray, width: float) -> np.ndarray:
    """Extend the (M, 2) (u, v) polyline beyond P[0] along its end tangent while inside mask."""
    H, W = mask.shape
    if len(P) < 2:
        return P
    d = np.cumsum(np.concatenate([[0.0], np.linalg.norm(np.diff(P, axis=0), axis=1)]))
    j = int(np.searchsorted(d, min(1.5 * width, d[-1] * 0.5)))
    j = max(1, min(j, len(P) - 1))
    t = P[0] - P[j]
    n = np.linalg.norm(t)
    if n < 1e-9:
        return P
    t /= n
    ext = []
    step = 0.5
    for k in range(1, int(2.0 * width / step) + 1):
        q = P[0] + k * step * t
        u, v = int(round(q[0])), int(round(q[1]))
        if not (0 <= u < W and 0 <= v < H) or not mask[v, u]:
            break
        ext.append(q)
    if not ext:
        return P
    # the centreline ends where the mask ends: half a pixel beyond the last mask pixel centre
    last = ext[-1] + 0.5 * step * t
    return np.concatenate([[last], P], axis=0)


def extract_line_graphs(
    mask: np.ndarray, *, min_area_px: int = 30, merge_widths: float = MERGE_WIDTHS
) -> list[LineGraph]:
    """(H, W) bool mask -> every DLO as a dense ordered (u, v) polyline with its width.

    Longest first.
    """
    m = _cleaned_mask(mask, min_area_px)
    return [] if m is None else _line_graphs_of_clean(m, merge_widths=merge_widths)


def _line_graphs_of_clean(m: np.ndarray, *, merge_widths: float = MERGE_WIDTHS) -> list[LineGraph]:
    """`extract_line_graphs` of an (H, W) bool mask already cleaned of its specks; a mask of
    more than MAX_THINNED_PX foreground pixels is read at 1/2, 1/4, ... of its resolution,
    the first that holds at most that many (the thinning's time grows with them)."""
    scale = 1
    while np.count_nonzero(m) > MAX_THINNED_PX * scale * scale:
        scale *= 2
    if scale == 1:
        return _line_graphs_at_scale(m, merge_widths=merge_widths)
    H, W = m.shape
    size = (-(-W // scale), -(-H // scale))
    small = cv2.resize(m.view(np.uint8) * np.uint8(255), size, interpolation=cv2.INTER_AREA)
    # a coarse pixel (i, j) covers fine pixels [i s, (i + 1) s): its centre is i s + (s - 1) / 2
    return [
        LineGraph(lg.dense_px * scale + (scale - 1) / 2.0, lg.width_px * scale)
        for lg in _line_graphs_at_scale(small >= 128, merge_widths=merge_widths)
    ]


def _line_graphs_at_scale(m: np.ndarray, *, merge_widths: float) -> list[LineGraph]:
    """The line graphs of an (H, W) bool mask cleaned of its specks, at its resolution."""
    dt = cv2.distanceTransform(m.astype(np.uint8), cv2.DIST_L2, 5)
    skel = zhang_suen_thinning(m)
    if not skel.any():
        return []
    width_all = float(max(1.0, 2.0 * np.median(dt[skel]) - 1.0))
    g = _pruned_graph(skel, width_all)
    internal, root = _crossing_clusters(g, merge_widths * width_all)
    near, far = DIR_NEAR_WIDTHS * width_all, max(4.0, DIR_FAR_WIDTHS * width_all)
    link = _branch_links(g, internal, root, near, far)
    deg = _degree(g)
    tips = np.array(
        [g.node_center[n] for n in range(len(deg)) if deg[n] == 1 and not g.node_is_junction[n]]
    ).reshape(-1, 2)
    chains = _join_chain_ends(_walked_chains(g, internal, link), width_all, near, far, tips)
    out = [lg for ch in chains if (lg := _chain_line_graph(ch, m, dt, width_all)) is not None]
    out.sort(key=lambda lg: -lg.length_px)
    return out


def _cleaned_mask(mask: np.ndarray, min_area_px: int) -> np.ndarray | None:
    """(H, W) mask -> (H, W) bool without its 8-connected specks under min_area_px px; None
    where nothing is left."""
    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask: expected a 2D array, got shape {m.shape}")
    m = m.astype(bool)
    m8 = m.view(np.uint8)
    contours, _ = cv2.findContours(m8, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    if not contours:
        return None
    # a component's pixel count from its outline alone (Pick: area + perimeter / 2 + 1);
    # only those that may be small are counted exactly
    small = [
        c for c in contours if cv2.contourArea(c) + cv2.arcLength(c, True) / 2 + 1 < 4 * min_area_px
    ]
    if small:
        n, lab, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
            m8, 8, cv2.CV_32S, cv2.CCL_GRANA
        )
        keep = np.zeros(n, dtype=bool)
        keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_px
        m = keep[lab]
    return m if m.any() else None


def _pruned_graph(skel: np.ndarray, width_all: float) -> _Graph:
    """The (H, W) bool skeleton's pixel graph, its spurs (thinning artefacts shorter than
    SPUR_WIDTHS x width_all px) pruned and its pass-through nodes contracted."""
    g = _build_graph(skel)
    _contract_pass_through(g)
    _prune_spurs(g, max(3.0, SPUR_WIDTHS * width_all))
    _contract_pass_through(g)
    return g


def _crossing_clusters(g: _Graph, merge_px: float) -> tuple[np.ndarray, list[int]]:
    """Junctions (of degree >= 3) joined by a segment shorter than merge_px px form one
    crossing cluster -> ((n_segs,) bool: the segment lies inside a cluster, the cluster of
    every node (its union-find root))."""
    nn = len(g.node_is_junction)
    parent = list(range(nn))

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    deg = _degree(g)
    internal = np.zeros(len(g.segs), dtype=bool)
    for i, s in enumerate(g.segs):
        if not s.alive or s.a == s.b:
            continue
        if (
            g.node_is_junction[s.a]
            and g.node_is_junction[s.b]
            and deg[s.a] >= 3
            and deg[s.b] >= 3
            and s.length < merge_px
        ):
            internal[i] = True
            parent[find(s.a)] = find(s.b)
    return internal, [find(x) for x in range(nn)]


_Branch = tuple[int, int]  # (segment index, side 0 = its start / 1 = its end)


def _branch_links(
    g: _Graph, internal: np.ndarray, root: list[int], near: float, far: float
) -> dict[_Branch, _Branch | None]:
    """At every cluster its branches paired by minimal bending (`_best_pairing`, directions
    measured near..far px along them) -> {branch: the branch it continues into, or None};
    ValueError where more than MAX_CROSSING_BRANCHES meet at one cluster (noise, not DLOs)."""
    branches: dict[int, list[_Branch]] = {}
    for i, s in enumerate(g.segs):
        if not s.alive or internal[i]:
            continue
        for side, node in ((0, s.a), (1, s.b)):
            branches.setdefault(root[node], []).append((i, side))
    worst = max((len(br) for br in branches.values()), default=0)
    if worst > MAX_CROSSING_BRANCHES:
        raise ValueError(
            f"mask: {worst} branches of its skeleton meet at one place, which no DLOs do "
            f"(at most {MAX_CROSSING_BRANCHES}): is it a DLO mask?"
        )
    link: dict[_Branch, _Branch | None] = {}
    for _, br in branches.items():
        if len(br) == 1:
            link[br[0]] = None
            continue
        dirs, tips, free = [], [], []
        for i, side in br:
            px = g.segs[i].px if side == 0 else g.segs[i].px[::-1]
            dirs.append(_branch_dir(px, near, far))
            tips.append(px[0].astype(np.float64))
            other = g.segs[i].b if side == 0 else g.segs[i].a
            free.append(not g.node_is_junction[other])
        pairs = _best_pairing(dirs, tips, free)
        for b in br:
            link[b] = None
        for a, b in pairs:
            link[br[a]] = br[b]
            link[br[b]] = br[a]
    return link


def _walked_chains(
    g: _Graph, internal: np.ndarray, link: dict[_Branch, _Branch | None]
) -> list[np.ndarray]:
    """The segments walked end to end through their links -> chains (M, 2) (row, col) px:
    from every free end, then the closed loops without one."""
    visited = np.zeros(len(g.segs), dtype=bool)
    chains: list[np.ndarray] = []

    def walk(i: int, side: int) -> np.ndarray:
        parts: list[np.ndarray] = []
        while True:
            visited[i] = True
            px = g.segs[i].px if side == 0 else g.segs[i].px[::-1]
            px = px.astype(np.float64)
            if parts:
                parts.append(_densify(np.stack([parts[-1][-1], px[0]]), 1.0)[1:-1])
            parts.append(px)
            nxt = link.get((i, 1 - side))
            if nxt is None or visited[nxt[0]]:
                break
            i, side = nxt
        return np.concatenate([p for p in parts if len(p)], axis=0)

    for (i, side), partner in list(link.items()):
        if partner is None and not visited[i]:
            chains.append(walk(i, side))
    for i, s in enumerate(g.segs):  # closed loops without free ends
        if s.alive and not internal[i] and not visited[i]:
            chains.append(walk(i, 0))
    return chains


def _chain_line_graph(
    ch: np.ndarray, m: np.ndarray, dt: np.ndarray, width_all: float
) -> LineGraph | None:
    """A chain (M, 2) (row, col) px -> its smoothed (u, v) polyline, extended at both ends to
    the end of the (H, W) mask m, with its width from the distance transform dt (H, W) px;
    None where shorter than MIN_CHAIN_WIDTHS x width_all px (noise)."""
    uv = ch[:, ::-1].copy()  # (row, col) -> (u, v)
    if arc_length(uv) < MIN_CHAIN_WIDTHS * width_all:
        return None
    rr, cc = ch[:, 0].astype(int), ch[:, 1].astype(int)
    # the skeleton runs on pixel centres up to half a pixel off the true centreline, so the
    # median distance to the background is about half the width (unbiased on rendered bands)
    w = float(max(1.0, 2.0 * np.median(dt[rr, cc])))
    uv = _smooth(uv, max(3, int(round(w / 2)) | 1))
    uv = _extend_end(uv, m, w)
    uv = _extend_end(uv[::-1], m, w)[::-1]
    return LineGraph(dense_px=uv, width_px=w)


# ----------------------------------------------------------------------------- public API


@dataclass(frozen=True)
class Perceived:
    """A perceived DLO: 16 nodes (16, 2) m robot xy, length m, dense (M, 2) px (u, v), width px."""

    shape: np.ndarray
    length: float
    dense_px: np.ndarray
    width_px: float
    dense_robot: np.ndarray  # (M, 2) m


def orient_nodes(nodes: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """(n, 2) -> (n, 2): node 0 nearer node 0 of `previous` (mean node distance), else smaller x."""
    P = np.asarray(nodes, dtype=np.float64)
    if previous is not None:
        prev = np.asarray(previous, dtype=np.float64)
        if prev.ndim != 2 or prev.shape[1] != 2 or prev.shape[0] < 2:
            raise ValueError("previous: expected an (n, 2) shape")
        if prev.shape[0] != P.shape[0]:
            prev = resample_by_count(prev, P.shape[0])
        fwd = np.linalg.norm(P - prev, axis=1).mean()
        bwd = np.linalg.norm(P[::-1] - prev, axis=1).mean()
        return P if fwd <= bwd else P[::-1].copy()
    return P if P[0, 0] <= P[-1, 0] else P[::-1].copy()


def _perceive_graph(
    lg: LineGraph,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    table_z: float,
    previous: np.ndarray | None,
    n_nodes: int,
) -> Perceived:
    """Back-project one line graph and resample it."""
    dense_robot = backproject_to_plane(
        lg.dense_px, intrinsics=intrinsics, T_robot_camera=T_robot_camera, table_z=table_z
    )[:, :2]
    nodes = resample_by_count(dense_robot, n_nodes)
    oriented = orient_nodes(nodes, previous)
    flipped = not np.allclose(oriented[0], nodes[0])
    dense_px = lg.dense_px[::-1].copy() if flipped else lg.dense_px
    dense_robot = dense_robot[::-1].copy() if flipped else dense_robot
    return Perceived(
        shape=oriented,
        length=arc_length(dense_robot),
        dense_px=dense_px,
        width_px=lg.width_px,
        dense_robot=dense_robot,
    )


def perceive_all(
    mask: np.ndarray,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    table_z: float = 0.0,
    previous: np.ndarray | None = None,
    n_nodes: int = N_NODES,
) -> list[Perceived]:
    """(H, W) bool mask -> every DLO, longest first: 16 nodes (16, 2) m robot xy and length m."""
    if n_nodes < 2:
        raise ValueError("n_nodes: must be >= 2")
    intrinsics = as_intrinsics(intrinsics)
    return [
        _perceive_graph(
            lg,
            intrinsics=intrinsics,
            T_robot_camera=T_robot_camera,
            table_z=table_z,
            previous=previous,
            n_nodes=n_nodes,
        )
        for lg in extract_line_graphs(mask)
    ]


def perceive_mask(
    mask: np.ndarray,
    *,
    intrinsics: Intrinsics | dict[str, Any],
    T_robot_camera: np.ndarray,
    table_z: float = 0.0,
    previous: np.ndarray | None = None,
    n_nodes: int = N_NODES,
) -> Perceived:
    """(H, W) bool mask -> the longest DLO: 16 nodes (16, 2) m robot xy, its length m."""
    lgs = extract_line_graphs(mask)
    if not lgs:
        raise ValueError("mask: no DLO found")
    return _perceive_graph(
        lgs[0],
        intrinsics=intrinsics,
        T_robot_camera=T_robot_camera,
        table_z=table_z,
        previous=previous,
        n_nodes=n_nodes,
    )
