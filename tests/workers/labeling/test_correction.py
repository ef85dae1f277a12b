"""Tests of the CNN centreline correction (oracle net geometry; shipped weights on a render)."""

import cv2
import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree
from torch import nn

from models.corrector import DEFAULT_WEIGHTS, CorrectorConfig, load_corrector
from workers.labeling.correction import (
    CnnCorrector,
    CorrectorOptions,
    SilhouetteOptions,
    correct_clicks,
    extract_crops,
    load_default_corrector,
    polyline_tangents,
    snap_to_edges,
)
from workers.labeling.correction.polylines import local_median as _local_median
from workers.synth import crops as C


class OracleNet(nn.Module):
    """Logits = darkness of each column in the central rows (the DLO is dark on white)."""

    def __init__(self, flat: bool = False):
        super().__init__()
        self.config = CorrectorConfig()
        self.flat = flat

    def forward(self, x):
        s = x.shape[-1]
        if self.flat:
            return torch.zeros(x.shape[0], s)
        prof = x[:, :, s // 2 - 4 : s // 2 + 4, :].mean(dim=(1, 2))
        return -8.0 * prof


def _scene(seed=0, width=7.0, textured=False, size=200):
    rng = np.random.default_rng(seed)
    if textured:
        img = C._background(rng, size, size)
    else:
        img = np.full((size, size, 3), 230.0, np.float32)
    t = np.linspace(0, 1, 400)
    curve = np.stack([30 + 140 * t, 100 + 35 * np.sin(2.5 * t * np.pi)], 1)
    if textured:
        C._draw_tube(rng, img, curve, width, shadow=False)
    else:
        yy, xx = np.mgrid[0:size, 0:size]
        d, _ = cKDTree(curve).query(np.stack([xx.ravel(), yy.ravel()], 1))
        a = np.clip(width / 2 + 0.5 - d, 0, 1).reshape(size, size)
        img = (230 * (1 - a) + 40 * a)[..., None].repeat(3, 2).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), curve


def _shift(curve, px):
    tg = polyline_tangents(curve)
    n = np.stack([tg[:, 1], -tg[:, 0]], 1)
    return curve + px * n


def _mean_dist(uv, curve, margin=10):
    tree = cKDTree(curve)
    d, _ = tree.query(uv[margin:-margin] if len(uv) > 3 * margin else uv)
    return float(d.mean())


def test_extract_crops_puts_dlo_at_offset_column():
    img, curve = _scene()
    i = 200
    tg = polyline_tangents(curve)[i : i + 1]
    n = np.array([tg[0, 1], -tg[0, 0]])
    q = curve[i] + 5.0 * n  # crop centre 5 px along +n: DLO appears at -5 px
    win = 48.0
    crop = extract_crops(img, q[None], tg, np.array([win]), crop_size=48)[0]
    prof = crop[20:28].mean(axis=(0, 2))
    dark = np.clip(prof.max() - prof, 0, None)
    col = float((dark * np.arange(48)).sum() / dark.sum())
    assert abs((col - 23.5) * win / 48 - (-5.0)) <= 0.5


def test_oracle_correction_moves_points_back():
    img, curve = _scene()
    corr = CnnCorrector(OracleNet(), manifest={"model_name": "oracle", "weights_sha256": "x"})
    shifted = _shift(curve, 4.0)
    assert _mean_dist(shifted, curve) > 3.5
    uv, w, conf = corr(img, shifted, np.full(len(shifted), 7.0))
    assert uv.shape[1] == 2 and len(uv) == len(w) == len(conf)
    assert _mean_dist(uv, curve) < 1.0
    assert np.allclose(w, 7.0)
    assert corr.model_name == "oracle" and corr.weights_sha256 == "x"


def test_low_confidence_keeps_spline_position():
    img, curve = _scene()
    corr = CnnCorrector(OracleNet(flat=True), options=CorrectorOptions(extend_max_px=0))
    shifted = _shift(curve, 4.0)
    uv, _, conf = corr(img, shifted, np.full(len(shifted), 7.0))
    assert np.all(conf == 0)
    assert _mean_dist(uv, shifted) < 0.5


def test_validation_errors():
    corr = CnnCorrector(OracleNet())
    img, curve = _scene()
    with pytest.raises(ValueError, match="image"):
        corr(img[..., 0], curve, np.full(len(curve), 7.0))
    with pytest.raises(ValueError, match="centreline_px"):
        corr(img, curve[:1], np.full(1, 7.0))
    with pytest.raises(ValueError, match="width_px"):
        corr(img, curve, np.full(len(curve), -1.0))
    with pytest.raises(ValueError, match="clicks_px"):
        correct_clicks(corr, img, curve[:1], 7.0)
    with pytest.raises(ValueError, match="end_band"):
        CnnCorrector(OracleNet(), options=CorrectorOptions(end_band=0.5))


def test_correct_clicks_2d_case():
    img, curve = _scene()
    clicks = _shift(curve, 4.0)[::40]
    uv, w, conf = correct_clicks(CnnCorrector(OracleNet()), img, clicks, 7.0)
    assert _mean_dist(uv, curve) < 1.0


@pytest.mark.usefixtures("shipped_weights")
@pytest.mark.parametrize("seed,width", [(3, 7.0), (5, 10.0)])
def test_shipped_weights_correct_rendered_dlo(seed, width):
    torch.set_num_threads(1)
    img, curve = _scene(seed=seed, width=width, textured=True)
    corr = load_default_corrector()
    assert len(corr.weights_sha256) == 64
    shifted = _shift(curve, 4.0)
    uv, w, conf = corr(img, shifted, np.full(len(shifted), width))
    assert _mean_dist(uv, curve) < 1.5
    assert conf.max() > 0.5


@pytest.mark.usefixtures("shipped_weights")
def test_shipped_weights_correct_a_dlo_wider_than_the_training_window_cap():
    """A 45 px DLO: its crop window (8 x the width) is larger than the 192 px the training
    capped it at, so that the DLO spans the crop columns the network was trained on (capped at
    192, the corrected line lay 0.51 px off and the mask's IoU was 0.977 here)."""
    from workers.labeling.masks import mask_iou, polyline_mask_2d

    torch.set_num_threads(1)
    rng = np.random.default_rng(2)
    size, width = 600, 45.0
    img = C._background(rng, size, size)
    t = np.linspace(0, 1, 1200)
    curve = np.stack([90 + 420 * t, 300 + 105 * np.sin(2.5 * t * np.pi)], 1)
    C._draw_tube(rng, img, curve, width, shadow=False)
    img = np.clip(img, 0, 255).astype(np.uint8)
    corr = load_default_corrector()
    shifted = _shift(curve, 6.0)
    uv, w, _ = corr(img, shifted, np.full(len(shifted), width))
    assert _mean_dist(uv, curve, margin=60) < 0.3
    truth = polyline_mask_2d(curve, width, (size, size))
    assert mask_iou(polyline_mask_2d(uv, w, (size, size)), truth) > 0.99


def test_extract_crops_rows_are_the_centre_rows_of_the_square_crop():
    img, curve = _scene(textured=True)
    pts = curve[[100, 200, 300]]
    tg = polyline_tangents(curve)[[100, 200, 300]]
    win = np.array([40.0, 56.0, 70.0])
    square = extract_crops(img, pts, tg, win, crop_size=48)
    narrow = extract_crops(img, pts, tg, win, crop_size=48, rows=24)
    assert narrow.shape == (3, 24, 48, 3)
    diff = np.abs(narrow.astype(int) - square[:, 12:36].astype(int))
    assert diff.max() <= 1  # the same samples (interpolation rounding aside)


@pytest.mark.parametrize("overshoot", [10.0, -8.0])
def test_ends_are_located_where_the_dlo_stops(overshoot):
    """A centreline running 10 px past the DLO's tip (or stopping 8 px short of it) ends, after
    correction, where the DLO's round cap ends: the tip minus half a width."""
    size, width = 200, 7.0
    x = np.linspace(30.0, 150.0, 241)
    curve = np.stack([x, 90 + 0.004 * (x - 30) ** 2], 1)  # gently bent, ~straight at the tip
    yy, xx = np.mgrid[0:size, 0:size]
    dist, _ = cKDTree(curve).query(np.stack([xx.ravel(), yy.ravel()], 1))
    a = np.clip(width / 2 + 0.5 - dist, 0, 1).reshape(size, size)
    img = (225 * (1 - a) + 50 * a)[..., None].repeat(3, 2).clip(0, 255).astype(np.uint8)
    end = curve[-1]
    t_end = (curve[-1] - curve[-3]) / np.linalg.norm(curve[-1] - curve[-3])
    if overshoot > 0:
        line = np.vstack([curve, end + np.arange(1, overshoot + 1)[:, None] * t_end])
    else:
        line = curve[curve[:, 0] <= end[0] + overshoot]
    corr = CnnCorrector(OracleNet(), options=CorrectorOptions(extend_max_px=0))
    uv, _, _ = corr(img, line, np.full(len(line), 7.0))
    assert np.linalg.norm(uv[-1] - end) <= 1.5, (uv[-1], end)
    off = CnnCorrector(OracleNet(), options=CorrectorOptions(extend_max_px=0, locate_ends=False))
    uv_off, _, _ = off(img, line, np.full(len(line), 7.0))
    assert np.linalg.norm(uv_off[-1] - end) > 4.0  # without it the end stays where it was


def test_an_end_is_located_by_the_dlo_body_beside_a_highlight_that_fades_before_the_cap():
    """A dark 14 px DLO whose highlight along the axis has nearly the table's colour and stops
    where the round cap begins: along the axis alone the end is found at the cap's start or,
    as here, not at all (the highlight hardly differs from the table); the lines beside the
    axis see where the cap ends."""
    size, width = 200, 14.0
    x = np.linspace(30.0, 140.0, 221)
    curve = np.stack([x, 100 + 0.003 * (x - 30) ** 2], 1)
    yy, xx = np.mgrid[0:size, 0:size]
    dist, j = cKDTree(curve).query(np.stack([xx.ravel(), yy.ravel()], 1))
    a = np.clip(width / 2 + 0.5 - dist, 0, 1).reshape(size, size)
    shine = ((dist < 0.2 * width) & (j < len(curve) - 1)).reshape(size, size)
    body = np.where(shine[..., None], [200, 215, 210], [40, 60, 90])
    img = np.array([210, 220, 215]) * (1 - a[..., None]) + body * a[..., None]
    img = cv2.GaussianBlur(img.clip(0, 255).astype(np.uint8), (0, 0), 0.8)
    end = curve[-1]
    t_end = (curve[-1] - curve[-3]) / np.linalg.norm(curve[-1] - curve[-3])
    line = np.vstack([curve, end + np.arange(1, 11)[:, None] * t_end])  # 10 px past the tip
    kw = dict(extend_max_px=0, edge_snap=False)  # (the oracle net keeps the line where it is)
    uv, _, _ = CnnCorrector(OracleNet(flat=True), options=CorrectorOptions(**kw))(
        img, line, np.full(len(line), width)
    )
    assert abs((uv[-1] - end) @ t_end) <= 1.5, (uv[-1], end)
    axis = CnnCorrector(OracleNet(flat=True), options=CorrectorOptions(end_band=0.0, **kw))
    uv_axis, _, _ = axis(img, line, np.full(len(line), width))
    assert abs((uv_axis[-1] - end) @ t_end) > 4.0, (uv_axis[-1], end)  # (it sees no end)


def _tube_coords(width: float, size: int):
    """A curved DLO's true centreline (K, 2) px and, per pixel of a size x size image, its
    distance to it (px) and its signed position across it (-1 .. 1 on the DLO)."""
    t = np.linspace(0, 1, 600)
    curve = np.stack([25 + 170 * t, 110 + 25 * np.sin(1.5 * t * np.pi)], 1)
    yy, xx = np.mgrid[0:size, 0:size]
    q = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    d, j = cKDTree(curve).query(q)
    tg = polyline_tangents(curve)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    return curve, d, ((q - curve[j]) * nrm[j]).sum(1) / (width / 2)


def _shaded_tube(width: float, size: int = 220, seed: int = 0):
    """A DLO lit from one side: dark limb on the left, highlight right of centre, on a
    background of another hue; (image uint8, true centreline (K, 2) px)."""
    rng = np.random.default_rng(seed)
    curve, d, s = _tube_coords(width, size)
    s = np.clip(s, -1, 1)
    nz = np.sqrt(1 - s**2)
    lam = np.clip(0.6 * nz + 0.45 * s, 0, 1)
    spec = 90 * np.exp(-(((s - 0.45) / 0.2) ** 2))
    col = np.array([200.0, 70, 60])[None] * (0.25 + 0.75 * lam)[:, None] + spec[:, None]
    a = np.clip(width / 2 + 0.5 - d, 0, 1)[:, None]
    bg = np.array([90.0, 150, 100])[None]
    img = (bg * (1 - a) + col * a).reshape(size, size, 3)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    img += rng.normal(0, 2.0, img.shape).astype(np.float32)
    return np.clip(img, 0, 255).astype(np.uint8), curve


def _signed_offset(uv, curve, margin=20):
    tg = polyline_tangents(curve)
    nrm = np.stack([tg[:, 1], -tg[:, 0]], 1)
    _, j = cKDTree(curve).query(uv)
    off = ((uv - curve[j]) * nrm[j]).sum(1)
    return off[margin:-margin]


def test_snap_to_edges_centres_a_thick_shaded_dlo_on_its_silhouette():
    """A centreline 1.2 px off the centre of a 16 px DLO (where shading pulls a network) moves
    to the midpoint between the two silhouette edges, within 0.25 px."""
    width = 16.0
    img, curve = _shaded_tube(width)
    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    start = _shift(curve, 1.2)
    uv, moved = snap_to_edges(edges, start, np.full(len(start), width))
    assert moved.mean() > 0.8
    off = _signed_offset(uv, curve)
    assert np.abs(off).mean() < 0.25, np.abs(off).mean()


@pytest.mark.parametrize(
    "case",
    ["thin", "far", "no edges"],
)
def test_snap_to_edges_leaves_what_it_cannot_trust(case):
    """Thin DLOs (the network resolves them better), lines further off than the shift gate,
    and images without a DLO keep the input position."""
    width = 6.0 if case == "thin" else 16.0
    img, curve = _shaded_tube(width)
    if case == "no edges":
        img = np.full_like(img, 120)
    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    start = _shift(curve, 4.0 if case == "far" else 1.0)
    uv, _ = snap_to_edges(edges, start, np.full(len(start), width))
    assert np.abs(uv - start).max() < 0.05


def test_corrector_ends_with_the_silhouette_step():
    """The corrector's last step is the silhouette centring: with a network that has no
    opinion (flat scores: every point keeps its position), a line 1.2 px off a thick DLO ends
    on its centre with edge_snap and stays off without it."""
    width = 18.0
    img, curve = _shaded_tube(width)
    start = _shift(curve, 1.2)
    kw = dict(extend_max_px=0, locate_ends=False)
    ws = np.full(len(start), width)
    plain, _, _ = CnnCorrector(
        OracleNet(flat=True), options=CorrectorOptions(edge_snap=False, **kw)
    )(img, start, ws)
    snapped, _, _ = CnnCorrector(OracleNet(flat=True), options=CorrectorOptions(**kw))(
        img, start, ws
    )
    assert abs(np.abs(_signed_offset(plain, curve)).mean() - 1.2) < 0.2
    assert np.abs(_signed_offset(snapped, curve)).mean() < 0.3


def test_correct_many_is_one_call_per_line_batched():
    """All lines of an image at once: the same result as one call per line, in fewer batches."""
    img, curve = _scene()
    corr = CnnCorrector(OracleNet())
    calls = []
    orig = corr.predict_offsets

    def counting(*a, **k):
        calls.append(len(a[1]))
        return orig(*a, **k)

    corr.predict_offsets = counting
    lines = [(_shift(curve, 4.0), np.full(len(curve), 7.0)), (_shift(curve[::-1], 3.0), 7.0)]
    singles = [corr(img, cl, w) for cl, w in lines]
    n_single = len(calls)
    calls.clear()
    many = corr.correct_many(img, lines)
    assert len(many) == 2 and len(calls) < n_single
    for (u1, w1, c1), (u2, w2, c2) in zip(singles, many, strict=True):
        assert u1.shape == u2.shape and np.allclose(u1, u2, atol=1e-4)
        assert np.allclose(w1, w2) and np.allclose(c1, c2, atol=1e-5)
    assert corr.correct_many(img, []) == []
    with pytest.raises(ValueError, match=r"lines\[1\].width_px"):
        corr.correct_many(img, [lines[0], (curve, -1.0)])


def test_inference_dtype_choices():
    from workers.hardware import inference_dtype

    assert inference_dtype("float32") is torch.float32
    assert inference_dtype("bfloat16") is torch.bfloat16
    assert inference_dtype("auto") in (torch.float32, torch.bfloat16)
    with pytest.raises(ValueError, match="dtype"):
        inference_dtype("float16")


def test_corrector_precision_choices(monkeypatch):
    from workers import hardware

    for dt in ("float32", "bfloat16", "int8"):
        assert hardware.corrector_precision(dt) == dt
    with pytest.raises(ValueError, match="dtype"):
        hardware.corrector_precision("float16")
    with pytest.raises(ValueError, match="int8 calibration"):
        hardware.corrector_precision("int8", int8_calibrated=False)
    # auto: bfloat16 with AMX; else int8 where the CPU runs it and the weights are calibrated,
    # else bfloat16 where the CPU has it natively, else float32
    for amx, int8_cpu, bf16_cpu, calibrated, want in (
        (False, True, True, True, "int8"),
        (True, True, True, True, "bfloat16"),
        (False, True, True, False, "bfloat16"),
        (False, False, True, True, "bfloat16"),
        (False, False, False, True, "float32"),
        (False, True, False, False, "float32"),
    ):
        flags = {"avx2", "avx512_bf16"} | ({"amx_bf16"} if amx else set())
        monkeypatch.setattr(hardware, "cpu_info", lambda f=flags: ("a CPU", f))
        monkeypatch.setattr(hardware, "cpu_has_int8_engine", lambda v=int8_cpu: v)
        monkeypatch.setattr(hardware, "cpu_has_native_bf16", lambda v=bf16_cpu: v)
        assert hardware.corrector_precision("auto", int8_calibrated=calibrated) == want


@pytest.mark.usefixtures("shipped_weights")
@pytest.mark.parametrize("dt", ["bfloat16", "int8"])
def test_bfloat16_and_int8_networks_correct_like_float32(dt):
    """The bfloat16 and int8 encoders land within a small fraction of a pixel of the float32
    one, and all on the DLO."""
    from workers.hardware import cpu_has_int8_engine

    if dt == "int8" and not cpu_has_int8_engine():
        pytest.skip("no int8 engine on this CPU")
    torch.set_num_threads(1)
    img, curve = _scene(seed=5, width=10.0, textured=True)
    shifted = _shift(curve, 4.0)
    out = {}
    for d in ("float32", dt):
        corr = load_default_corrector(options=CorrectorOptions(dtype=d))
        assert corr.precision == d
        assert corr.dtype is (torch.bfloat16 if d == "bfloat16" else torch.float32)
        out[d] = corr(img, shifted, np.full(len(shifted), 10.0))[0]
    assert _mean_dist(out["float32"], curve) < 1.5 and _mean_dist(out[dt], curve) < 1.5
    assert _mean_dist(out[dt], out["float32"]) < 0.15


@pytest.mark.usefixtures("shipped_weights")
def test_int8_corrector_survives_pickling_and_needs_a_calibration():
    import pickle

    from models.corrector import Encoder, Int8Encoder
    from workers.hardware import cpu_has_int8_engine
    from workers.labeling.correction import crops_to_tensor

    if not cpu_has_int8_engine():
        pytest.skip("no int8 engine on this CPU")
    torch.set_num_threads(1)
    corr = load_default_corrector(options=CorrectorOptions(dtype="int8"))
    assert isinstance(corr.net.enc, Int8Encoder)
    copy_ = pickle.loads(pickle.dumps(corr))  # (a worker process's copy: int8 made again)
    assert isinstance(copy_.net.enc, Int8Encoder) and isinstance(copy_._float_enc, Encoder)
    assert isinstance(corr.net.enc, Int8Encoder)  # pickling left the original as it was
    x = crops_to_tensor(np.random.default_rng(2).integers(0, 256, (9, 24, 48, 3)).astype(np.uint8))
    x = x.contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        assert torch.equal(corr._run(x), copy_._run(x))
        assert torch.equal(corr._run(x), corr.net(x))  # the frozen trace, the module
    net, man = load_corrector(DEFAULT_WEIGHTS)
    man.pop("int8")
    with pytest.raises(ValueError, match="int8 calibration"):
        CnnCorrector(net, manifest=man, options=CorrectorOptions(dtype="int8"))
    assert CnnCorrector(net, manifest=man).precision in ("bfloat16", "float32")


@pytest.mark.usefixtures("shipped_weights")
def test_auto_falls_back_from_an_int8_encoder_that_disagrees_or_fails(monkeypatch):
    """auto checks the int8 encoder on plain bands against float32 (`_int8_agrees`); where
    it disagrees (here: activation scales 50x too coarse, as misbehaving kernels would) the
    corrector runs in the precision auto takes without int8, as where the int8 kernels fail.
    An explicit int8 is kept, or its failure raised."""
    import copy

    from workers.hardware import cpu_has_int8_engine, cpu_has_native_bf16
    from workers.labeling.correction.precision import int8_agrees

    if not cpu_has_int8_engine():
        pytest.skip("no int8 engine on this CPU")
    net, man = load_corrector(DEFAULT_WEIGHTS)
    ok = CnnCorrector(net, manifest=man)
    assert int8_agrees(ok.net, ok._float_enc)
    bad = copy.deepcopy(man)
    bad["int8"]["convs"] = [[50 * scale, zp] for scale, zp in bad["int8"]["convs"]]
    auto = CnnCorrector(net, manifest=bad)
    assert auto.precision == ("bfloat16" if cpu_has_native_bf16() else "float32")
    assert not hasattr(auto, "_float_enc") and auto.dtype is getattr(torch, auto.precision)
    img, curve = _scene(seed=5, width=10.0, textured=True)
    shifted = _shift(curve, 4.0)
    assert _mean_dist(auto(img, shifted, np.full(len(shifted), 10.0))[0], curve) < 1.5
    assert (
        CnnCorrector(net, manifest=bad, options=CorrectorOptions(dtype="int8")).precision == "int8"
    )
    # int8 kernels that fail outright: auto falls back, an explicit int8 raises
    import workers.labeling.correction.precision as precision

    def no_kernels(*_a, **_k):
        raise RuntimeError("Didn't find engine for operation quantized::conv2d_prepack")

    monkeypatch.setattr(precision, "Int8Encoder", no_kernels)
    assert CnnCorrector(net, manifest=man).precision == auto.precision
    with pytest.raises(RuntimeError, match="engine"):
        CnnCorrector(net, manifest=man, options=CorrectorOptions(dtype="int8"))


@pytest.mark.usefixtures("shipped_weights")
def test_frozen_network_gives_the_modules_logits_and_survives_pickling():
    import pickle

    from workers.labeling.correction import crops_to_tensor

    torch.set_num_threads(1)
    corr = load_default_corrector(options=CorrectorOptions(dtype="float32"))
    plain = load_default_corrector(options=CorrectorOptions(dtype="float32", frozen=False))
    assert isinstance(corr._run.module, torch.jit.ScriptModule) and plain._run is plain.net
    rng = np.random.default_rng(1)
    for n in (1, 5, 64):  # batch sizes other than the trace's
        x = crops_to_tensor(rng.integers(0, 256, (n, 24, 48, 3)).astype(np.uint8))
        x = x.contiguous(memory_format=torch.channels_last)
        with torch.inference_mode():
            assert torch.equal(corr._run(x), plain.net(x))
    copy_ = pickle.loads(pickle.dumps(corr))  # a worker process's copy traces its own
    assert isinstance(copy_._run.module, torch.jit.ScriptModule) and copy_._run is not corr._run
    img, curve = _scene(seed=5, width=10.0, textured=True)
    shifted = _shift(curve, 4.0)
    ws = np.full(len(shifted), 10.0)
    assert np.array_equal(corr(img, shifted, ws)[0], plain(img, shifted, ws)[0])


def test_crops_to_tensor_normalises_like_the_training():
    from models.corrector import normalise_crops
    from workers.labeling.correction import crops_to_tensor

    rng = np.random.default_rng(0)
    crops = rng.integers(0, 256, (7, 24, 48, 3)).astype(np.uint8)
    crops[3] = 128  # flat crop: the std floor
    want = normalise_crops(torch.from_numpy(crops).permute(0, 3, 1, 2).float())
    got = crops_to_tensor(crops)
    assert got.shape == want.shape == (7, 3, 24, 48)
    assert torch.allclose(got, want, atol=1e-5)


@pytest.mark.parametrize("believed", [15.0, 17.0, 16.0])
def test_silhouette_measures_the_width_of_a_thick_dlo(believed):
    """A 16 px shaded DLO believed 15 or 17 px wide (the refined geometry's depth off by ~6 %):
    the width factor brings the believed width to the silhouette's within 0.4 px."""
    from workers.labeling.correction import silhouette

    img, curve = _shaded_tube(16.0)
    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    _, _, factor = silhouette(edges, _shift(curve, 0.5), np.full(len(curve), believed))
    assert abs(believed * factor - 16.0) < 0.4, believed * factor


def test_silhouette_keeps_the_width_it_cannot_measure():
    """Thin DLOs and images without edges get no width factor (NaN: keep the width)."""
    from workers.labeling.correction import silhouette

    img, curve = _shaded_tube(6.0)
    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    assert np.isnan(silhouette(edges, curve, np.full(len(curve), 6.5))[2])
    flat = np.full_like(edges, 120.0)
    assert np.isnan(silhouette(flat, curve, np.full(len(curve), 16.0))[2])
    img, curve = _shaded_tube(6.0)
    kw = dict(extend_max_px=0, locate_ends=False)
    _, w, _ = CnnCorrector(OracleNet(flat=True), options=CorrectorOptions(**kw))(
        img, curve, np.full(len(curve), 6.5)
    )
    assert np.allclose(w, 6.5)


def test_thin_lines_share_the_width_factor_of_wide_ones_from_one_geometry():
    """Projected instances of one view share its depth error: with shared_width a thin line
    takes the factor measured on a wide one; without it (clicked lines) it keeps its width."""
    wide, c_wide = _shaded_tube(18.0)
    thin, c_thin = _shaded_tube(6.0)
    img = np.concatenate([wide, thin], axis=0)  # the thin DLO's image below the wide one's
    c_thin = c_thin + [0.0, wide.shape[0]]
    corr = CnnCorrector(
        OracleNet(flat=True), options=CorrectorOptions(extend_max_px=0, locate_ends=False)
    )
    lines = [(c_wide, np.full(len(c_wide), 17.0)), (c_thin, np.full(len(c_thin), 6.0))]
    (_, w_wide, _), (_, w_thin, _) = corr.correct_many(img, lines, shared_width=True)
    factor = float(np.median(w_wide)) / 17.0
    assert factor > 1.02
    assert np.allclose(w_thin, 6.0 * factor)
    (_, _, _), (_, w_alone, _) = corr.correct_many(img, lines)
    assert np.allclose(w_alone, 6.0)


def test_a_width_factor_is_shared_only_when_most_wide_lines_measured_one():
    """Where most of a view's wide lines find no consistent edge pair, the one that did is as
    likely misled (chroma-subsampled JPEG renders): every line keeps its width."""
    wide, c_wide = _shaded_tube(18.0)
    thin, c_thin = _shaded_tube(6.0)
    flat = np.full_like(wide, int(np.median(wide)))
    corr = CnnCorrector(
        OracleNet(flat=True), options=CorrectorOptions(extend_max_px=0, locate_ends=False)
    )

    def widths(n_flat):
        img = np.concatenate([wide] + [flat] * n_flat + [thin], axis=0)
        lines = [(c_wide, np.full(len(c_wide), 17.0))]
        lines += [
            (c_wide + [0.0, (k + 1) * wide.shape[0]], np.full(len(c_wide), 17.0))
            for k in range(n_flat)
        ]
        lines.append((c_thin + [0.0, (n_flat + 1) * wide.shape[0]], np.full(len(c_thin), 6.0)))
        return [w for _, w, _ in corr.correct_many(img, lines, shared_width=True)]

    one_of_two = widths(1)
    factor = float(np.median(one_of_two[0])) / 17.0
    assert factor > 1.02
    assert np.allclose(one_of_two[-1], 6.0 * factor)  # half of the wide lines measured: shared
    one_of_three = widths(2)
    want = (17.0, 17.0, 17.0, 6.0)
    assert all(np.allclose(w, b) for w, b in zip(one_of_three, want, strict=True))


def test_corrector_rescales_the_width_to_the_silhouette():
    """An 18 px DLO believed 17 px wide: the corrector's width follows the silhouette (and
    keeps the belief with snap_width=False)."""
    img, curve = _shaded_tube(18.0)
    kw = dict(extend_max_px=0, locate_ends=False)
    ws = np.full(len(curve), 17.0)
    _, w_on, _ = CnnCorrector(OracleNet(flat=True), options=CorrectorOptions(**kw))(img, curve, ws)
    _, w_off, _ = CnnCorrector(
        OracleNet(flat=True), options=CorrectorOptions(snap_width=False, **kw)
    )(img, curve, ws)
    assert np.allclose(w_off, 17.0) and abs(float(np.median(w_on)) - 18.0) < 0.4


def test_short_gaps_are_bridged_along_the_dlo_direction():
    from workers.labeling.correction.columns import _bridge_gaps

    x = np.arange(200.0)
    uv = np.stack([x, 50 + 12 * np.exp(-0.5 * ((x - 100) / 6) ** 2)], 1)  # a 12 px bump
    si = np.arange(0, 200, 10)
    ok = np.abs(x[si] - 100) > 15  # the crops on the bump failed
    out = _bridge_gaps(uv, si, ok, 60.0)
    assert np.abs(out[80:121, 1] - 50).max() < 0.1 and np.array_equal(out[:80], uv[:80])
    # too long a gap (ends > 30 px apart), or a turn of over 60 degrees: left as it is
    assert np.array_equal(_bridge_gaps(uv, si, ok, 30.0), uv)
    bent = np.where(x[:, None] < 100, uv, np.stack([np.full(200, 100.0), x], 1))
    assert np.array_equal(_bridge_gaps(bent, si, ok, 60.0)[85:115], bent[85:115])


@pytest.mark.usefixtures("shipped_weights")
def test_shipped_weights_correct_a_sharp_bump_of_the_prior():
    """A 14 px wiggle of the projected line (an operator's bad touch): its crops see the DLO
    askew and fail; bridged from both sides, the next pass lands on the DLO."""
    torch.set_num_threads(1)
    img, curve = _scene(seed=3, width=12.0, textured=True)
    s = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    bump = 14.0 * np.exp(-0.5 * ((s - 93) / 10.0) ** 2)  # arc px, where the DLO is straight
    line = _shift(curve, 1.0) + bump[:, None] * np.stack(
        [polyline_tangents(curve)[:, 1], -polyline_tangents(curve)[:, 0]], 1
    )
    near = np.abs(s - 93) < 30
    errs = {}
    for factor in (6.0, 0.0):
        corr = load_default_corrector(options=CorrectorOptions(bridge_factor=factor))
        uv, _, _ = corr(img, line, np.full(len(line), 12.0))
        d, _ = cKDTree(uv).query(curve[near])
        errs[factor] = float(d.max())
    assert errs[6.0] < 2.0 < errs[0.0]


def test_limited_corrector_moves_points_by_at_most_its_limit():
    img, curve = _scene()
    corr = CnnCorrector(OracleNet(), options=CorrectorOptions(extend_max_px=0))
    tight = corr.limited(max_offset_factor=0.25, max_offset_px=1e9)
    assert tight.net is corr.net and corr.options.max_offset_factor == 1.5
    assert (
        tight.options.max_offset_factor == 0.25
        and tight.options.max_offset_px == corr.options.max_offset_px
    )
    near, far = _shift(curve, 1.0), _shift(curve, 4.0)  # 0.14 and 0.57 widths off
    uv, _, _ = tight(img, near, np.full(len(near), 7.0))
    assert _mean_dist(uv, curve) < 0.5
    uv, _, conf = tight(img, far, np.full(len(far), 7.0))
    assert _mean_dist(uv, far) < 0.5 and np.all(conf == 0)  # every move rejected: kept


def test_a_polish_trims_back_its_own_extension_but_not_the_line_as_given():
    """trim_ends False (`limited`, the polish): a line given 10 px past the DLO's tip keeps
    its end (the default trims it to the tip); a line given 20 px short is extended along the
    DLO, past its tip by up to a step, and that extension is trimmed back to the tip."""
    from workers.labeling.correction.extend import _extension_px

    size, width = 200, 7.0
    x = np.linspace(30.0, 150.0, 241)
    curve = np.stack([x, np.full(241, 90.0)], 1)
    yy, xx = np.mgrid[0:size, 0:size]
    dist, _ = cKDTree(curve).query(np.stack([xx.ravel(), yy.ravel()], 1))
    a = np.clip(width / 2 + 0.5 - dist, 0, 1).reshape(size, size)
    img = (225 * (1 - a) + 50 * a)[..., None].repeat(3, 2).clip(0, 255).astype(np.uint8)
    long = np.vstack([curve, [[150.0 + d, 90.0] for d in range(1, 11)]])
    corr = CnnCorrector(OracleNet())
    keep = corr.limited(max_offset_factor=1.5, max_offset_px=1e9, trim_ends=False)
    assert corr.options.trim_ends and not keep.options.trim_ends
    w = np.full(len(long), width)
    assert abs(corr(img, long, w)[0][-1, 0] - 150.0) <= 1.5
    assert keep(img, long, w)[0][-1, 0] >= 159.0
    short = curve[curve[:, 0] <= 130.0]
    uv, _, _ = keep(img, short, np.full(len(short), width))
    assert abs(uv[-1, 0] - 150.0) <= 1.5
    # the extension's length at each end
    line = np.stack([np.arange(10.0, 20.0), np.zeros(10)], 1)
    grown = np.vstack([[[7.0, 0.0], [8.5, 0.0]], line, [[21.0, 0.0]]])
    assert _extension_px(line, grown) == pytest.approx((3.0, 2.0))
    assert _extension_px(line, line) == (0.0, 0.0)


def test_limited_corrector_extends_the_ends_by_at_most_its_factor():
    size, width = 200, 7.0
    curve = np.stack([np.linspace(20.0, 180.0, 321), np.full(321, 100.0)], 1)
    yy, xx = np.mgrid[0:size, 0:size]
    dist, _ = cKDTree(curve).query(np.stack([xx.ravel(), yy.ravel()], 1))
    a = np.clip(width / 2 + 0.5 - dist, 0, 1).reshape(size, size)
    img = (225 * (1 - a) + 50 * a)[..., None].repeat(3, 2).clip(0, 255).astype(np.uint8)
    line = curve[curve[:, 0] <= 100]  # the DLO runs on for 80 px
    corr = CnnCorrector(OracleNet(), options=CorrectorOptions(locate_ends=False))
    capped = corr.limited(max_offset_factor=1.5, max_offset_px=1e9, extend_max_factor=1.5)
    assert (
        corr.options.extend_max_factor == float("inf") and capped.options.extend_max_factor == 1.5
    )
    free, _, _ = corr(img, line, np.full(len(line), 7.0))
    short, _, _ = capped(img, line, np.full(len(line), 7.0))
    assert free[:, 0].max() > 130  # up to extend_max_px (50 px) along the DLO
    assert 104 < short[:, 0].max() <= 100 + 1.5 * 7.0 + 1.0


def test_silhouette_gives_no_width_where_the_edge_pairs_disagree():
    """Half the DLO's length 18 px between its edges, half 16 px (edges of something else in
    one half): the ratios to the believed 17 px spread, and their median is no width."""
    from workers.labeling.correction import silhouette

    a, curve = _shaded_tube(18.0)
    b, _ = _shaded_tube(16.0)
    img = np.concatenate([a[:, :110], b[:, 110:]], axis=1)
    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    w = np.full(len(curve), 17.0)
    assert np.isnan(silhouette(edges, curve, w)[2])
    assert np.isfinite(silhouette(edges, curve, w, options=SilhouetteOptions(max_spread=1.0))[2])
    assert np.isfinite(silhouette(cv2.GaussianBlur(a.astype(np.float32), (0, 0), 0.7), curve, w)[2])


def test_single_pass_corrector_is_one_fine_pass_of_the_same_network():
    img, curve = _scene()
    corr = CnnCorrector(OracleNet(), options=CorrectorOptions(extend_max_px=0))
    one = corr.single_pass()
    assert one.net is corr.net and corr.options.iterations == 2
    assert (
        one.options.iterations == 1 and one.options.step_factor == corr.options.single_step_factor
    )
    assert (
        one.options.extend_step_factor
        == corr.options.later_step_factor
        != corr.options.extend_step_factor
    )
    near = _shift(curve, 1.5)
    uv, _, _ = one(img, near, np.full(len(near), 7.0))
    assert _mean_dist(uv, curve) < 0.5


def _limbed_tube(
    width: float,
    size: int = 220,
    *,
    limb: float = 120.0,
    background: float = 60.0,
    shadow_px: float = 0.0,
    shadow: float = 10.0,
):
    """A DLO whose left side is a thin dim limb (0.2 x the width, the shaded side) before a
    bright highlight: the limb-to-highlight step inside the DLO is stronger than the step from
    the background to the limb, its silhouette; shadow_px: a shadow that wide on the table
    beside the other side; grey levels limb, background, shadow (highlight 220, rest of the DLO
    200); (image uint8, true centreline (K, 2) px)."""
    curve, d, s = _tube_coords(width, size)
    col = np.where(s < -0.6, limb, np.where(s < 0.1, 220.0, 200.0))
    a = np.clip(width / 2 + 0.5 - d, 0, 1)
    bg = np.where((s > 1) & (s < 1 + shadow_px / (width / 2)), shadow, background)
    img = (bg * (1 - a) + col * a).reshape(size, size)
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    return np.clip(np.repeat(img[..., None], 3, 2), 0, 255).astype(np.uint8), curve


def _centred_on_its_silhouette(img, curve, width):
    """Assert that a line 0.8 px off the DLO is centred within 0.25 px and its width measured
    within 3 %; returns (the edge image, that line)."""
    from workers.labeling.correction import silhouette

    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    start = _shift(curve, 0.8)
    uv, moved, factor = silhouette(edges, start, np.full(len(start), width))
    assert moved.mean() > 0.8
    assert np.abs(_signed_offset(uv, curve)).mean() < 0.25
    assert abs(factor - 1.0) < 0.03
    return edges, start


def test_silhouette_takes_the_outer_edge_of_a_dlo_with_a_dim_limb():
    """The edge may be the outermost gradient peak of >= 0.15 x the strongest: an 18 px DLO
    with a dim limb is centred within 0.25 px and its width measured; taking the strongest step
    (outer_fraction 0) finds the limb's inner side, a pair too narrow to trust, and leaves the
    line 0.8 px off."""
    from workers.labeling.correction import silhouette

    img, curve = _limbed_tube(18.0)
    edges, start = _centred_on_its_silhouette(img, curve, 18.0)
    uv0, moved0, _ = silhouette(
        edges, start, np.full(len(start), 18.0), options=SilhouetteOptions(outer_fraction=0.0)
    )
    assert moved0.mean() < 0.3 and np.abs(_signed_offset(uv0, curve)).mean() > 0.6


def test_silhouette_finds_a_shaded_limb_on_a_dark_table():
    """A pale DLO whose shaded limb is nearly the dark table's grey: the limb's outer step is
    0.23 x its inner one (30 against 130 grey levels). The outermost peak of >= 0.15 x the
    strongest finds it and the DLO is centred; at 0.3 only the inner step is a candidate, a pair
    too narrow to trust, and the line stays 0.8 px off."""
    from workers.labeling.correction import silhouette

    img, curve = _limbed_tube(18.0, limb=90.0, background=60.0)
    edges, start = _centred_on_its_silhouette(img, curve, 18.0)
    uv3, moved3, _ = silhouette(
        edges, start, np.full(len(start), 18.0), options=SilhouetteOptions(outer_fraction=0.3)
    )
    assert moved3.mean() < 0.3 and np.abs(_signed_offset(uv3, curve)).mean() > 0.6


def test_silhouette_keeps_a_cast_shadow_out_of_the_width():
    """A dark shadow beside a DLO on a pale table adds an outer gradient peak past its
    silhouette, over half the DLO's own step: the pair of edges nearest the expected width is
    the silhouette's, so the DLO is centred and its width measured as without the shadow."""
    img, curve = _limbed_tube(18.0, limb=220.0, background=150.0, shadow_px=3.0, shadow=40.0)
    _centred_on_its_silhouette(img, curve, 18.0)


def _lit_tube_with_a_shadow(width: float, shadow_px: float, size: int = 220):
    """A green DLO on a brown table, lit from its right: a lit side brighter than the table, a
    shaded limb (its left 15 %, the same green in shade) darker than it, and the DLO's cast
    shadow (the table at 70 %) shadow_px wide beside its right side; (image uint8, true
    centreline (K, 2) px)."""
    curve, d, s = _tube_coords(width, size)
    table = np.array([130.0, 120.0, 90.0])
    lit, limb = np.array([110.0, 190.0, 120.0]), np.array([60.0, 105.0, 66.0])
    col = np.where((s < -0.7)[:, None], limb, lit)
    a = np.clip(width / 2 + 0.5 - d, 0, 1)[:, None]
    shade = ((s > 1) & (s < 1 + shadow_px / (width / 2)))[:, None]
    bg = np.where(shade, 0.7 * table, table)
    img = cv2.GaussianBlur(
        (bg * (1 - a) + col * a).reshape(size, size, 3).astype(np.float32), (0, 0), 0.7
    )
    return np.clip(img, 0, 255).astype(np.uint8), curve


def test_silhouette_centres_a_lit_dlo_beside_its_cast_shadow():
    """Both silhouette steps of a lit tube go the same way (the lit side is brighter than the
    table, the shaded limb darker): the edges need not have opposite steps (the code before
    2026-12-17 asked for them and left the line 0.8 px off). The limb's inner step is the
    strongest on its side and, 2.7 px beyond the other side, the shadow's outer edge makes the
    wrong pair as wide as the DLO: it is known for a shadow's (the same hue inside and outside
    it, darker inside, unlike the DLO) and left out; without that rule and the shaded limb's
    (`test_silhouette_places_a_dlo_whose_limb_fades_into_the_table_by_its_lit_edge`: either
    alone centres it) the line ends ~1.7 px towards the shadow."""
    from workers.labeling.correction import silhouette

    img, curve = _lit_tube_with_a_shadow(18.0, 2.7)
    edges, start = _centred_on_its_silhouette(img, curve, 18.0)
    w = np.full(len(start), 18.0)
    for tol in ((0.0, 0.04), (0.04, 0.0)):  # either rule alone
        uv1, _, _ = silhouette(
            edges,
            start,
            w,
            options=SilhouetteOptions(shadow_chroma_tol=tol[0], limb_chroma_tol=tol[1]),
        )
        assert np.abs(_signed_offset(uv1, curve)).mean() < 0.25
    uv0, _, _ = silhouette(
        edges, start, w, options=SilhouetteOptions(shadow_chroma_tol=0.0, limb_chroma_tol=0.0)
    )
    assert np.abs(_signed_offset(uv0, curve)).mean() > 1.0


def _tube_fading_into_a_dark_table(width: float, size: int = 220):
    """A cyan DLO on a dark green table, lit from its right: its left 15 % is its shaded limb
    (the same cyan at 30 %), nearly the table's brightness and colour, so the limb's own edge
    is hardly a step (0.1 x the step inside the DLO down to the limb); (image uint8, true
    centreline (K, 2) px)."""
    curve, d, s = _tube_coords(width, size)
    table, lit = np.array([20.0, 50.0, 45.0]), np.array([20.0, 192.0, 188.0])
    col = np.where((s < -0.7)[:, None], 0.3 * lit, lit)
    a = np.clip(width / 2 + 0.5 - d, 0, 1)[:, None]
    img = cv2.GaussianBlur(
        (table * (1 - a) + col * a).reshape(size, size, 3).astype(np.float32), (0, 0), 0.7
    )
    return np.clip(img, 0, 255).astype(np.uint8), curve


def test_silhouette_places_a_dlo_whose_limb_fades_into_the_table_by_its_lit_edge():
    """Where one side shows only the step inside the DLO down to its shaded limb (the colour
    beyond it the DLO's own hue, darker, the table another hue), that step is no edge: the lit
    side's edge and the expected width place the DLO, within 0.25 px from 0.8 px off on either
    side, and the one-sided pairs measure no width. Taking the limb's step for the edge
    (limb_chroma_tol 0, as before 2026-12-18) makes a pair 15 % narrow, within the width
    tolerance: the line ends ~1.3 px towards the lit side and the width is measured 0.85 x."""
    from workers.labeling.correction import silhouette

    img, curve = _tube_fading_into_a_dark_table(18.0)
    edges = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    w = np.full(len(curve), 18.0)
    for off in (-0.8, 0.8):
        start = _shift(curve, off)
        uv, moved, factor = silhouette(edges, start, w)
        assert moved.mean() > 0.8
        assert np.abs(_signed_offset(uv, curve)).mean() < 0.25
        assert np.isnan(factor)
        uv0, _, factor0 = silhouette(
            edges, start, w, options=SilhouetteOptions(limb_chroma_tol=0.0)
        )
        assert np.abs(_signed_offset(uv0, curve)).mean() > 1.0 and factor0 < 0.9


def test_local_median_is_the_nanmedian_of_each_window():
    rng = np.random.default_rng(5)
    for _ in range(300):
        n = int(rng.integers(1, 120))
        x, ok = rng.normal(0, 3, n), rng.random(n) < rng.random()
        for r in (1, 3):
            pad = np.pad(np.where(ok, x, np.nan), r, constant_values=np.nan)
            win = np.lib.stride_tricks.sliding_window_view(pad, 2 * r + 1)
            some = np.isfinite(win).any(axis=1)
            want = np.zeros(n)
            if some.any():
                want[some] = np.nanmedian(win[some], axis=1)
            assert np.array_equal(_local_median(x, ok, r), want)


def _side_by_side(colours, *, size=220, width=7.0, gap=8.0):
    """Two DLOs of `colours` (RGB each) side by side, gap px centre to centre (touching), on a
    grey board -> image, their centrelines a and b, and the normal n that points from a to b."""
    t = np.linspace(0, 1, 500)
    a = np.stack([20 + 180 * t, 100 + 18 * np.sin(1.5 * t * np.pi)], 1)
    tg = polyline_tangents(a)
    n = np.stack([tg[:, 1], -tg[:, 0]], 1)
    b = a + gap * n
    rng = np.random.default_rng(0)
    img = np.full((size, size, 3), 200.0) + rng.normal(0, 3, (size, size, 3))
    yy, xx = np.mgrid[0:size, 0:size]
    q = np.stack([xx.ravel(), yy.ravel()], 1)
    for curve, colour in zip((a, b), colours, strict=True):
        d = cKDTree(curve).query(q)[0].reshape(size, size)
        alpha = np.clip(width / 2 + 0.5 - d, 0, 1)[..., None]
        shade = 0.8 + 0.2 * np.cos(np.clip(d / (width / 2), 0, 1) * np.pi / 2)[..., None]
        img = img * (1 - alpha) + alpha * np.array(colour, float) * shade
    return np.clip(img, 0, 255).astype(np.uint8), a, b, n


@pytest.mark.usefixtures("shipped_weights")
def test_a_line_gives_a_neighbour_of_another_colour_back():
    """Clicks on a blue DLO that stray onto the red one beside it over the middle third: alone,
    the net follows the red one there (8 px off the blue DLO); corrected with the red line, the
    blue line's detections on red move to the crop's best column off the red band."""
    torch.set_num_threads(1)
    img, a, b, n = _side_by_side([(200, 40, 40), (40, 60, 190)])
    s = np.linspace(0, 1, len(a))
    onto_a = 8.0 * np.exp(-0.5 * ((s - 0.5) / 0.12) ** 2)
    start_b = b - onto_a[:, None] * n
    err = {}
    for exclusive in (True, False):
        corr = load_default_corrector(options=CorrectorOptions(exclusive=exclusive))
        (ua, _, _), (ub, _, _) = corr.correct_many(img, [(a, 7.0), (start_b, 7.0)])
        mid = ub[len(ub) * 35 // 100 : len(ub) * 65 // 100]
        err[exclusive] = float(cKDTree(b).query(mid)[0].mean())
        assert cKDTree(a).query(ua[20:-20])[0].mean() < 1.0  # the red line keeps its DLO
    assert err[True] < 1.0 and err[False] > 4.0


@pytest.mark.usefixtures("shipped_weights")
def test_lines_of_one_colour_keep_their_detections():
    """No colour tells which of two grey DLOs a contested band belongs to: the lines are
    corrected as if each were alone in the image."""
    torch.set_num_threads(1)
    img, a, b, n = _side_by_side([(60, 60, 60), (60, 60, 60)])
    s = np.linspace(0, 1, len(a))
    start_b = b - 8.0 * np.exp(-0.5 * ((s - 0.5) / 0.12) ** 2)[:, None] * n
    lines = [(a, 7.0), (start_b, 7.0)]
    got = load_default_corrector(options=CorrectorOptions(exclusive=True)).correct_many(img, lines)
    ref = load_default_corrector(options=CorrectorOptions(exclusive=False)).correct_many(img, lines)
    for (u1, w1, c1), (u2, w2, c2) in zip(got, ref, strict=True):
        assert np.array_equal(u1, u2) and np.array_equal(w1, w2) and np.array_equal(c1, c2)


def test_edges_near_is_the_whole_edge_image_there():
    """The silhouette's edge image blurred over a crop only (`PreparedImage.edges_near`) has
    the whole image's values to the bit, away from and at the image's borders."""
    from workers.labeling.correction.prepared import PreparedImage

    img = np.random.default_rng(3).integers(0, 256, (120, 160, 3), dtype=np.uint8)
    full = PreparedImage(img).edges
    for pts, reach in (([[40.3, 50.7], [90.2, 70.1]], 6.0), ([[1.0, 2.0], [150.5, 30.0]], 9.0)):
        crop, origin = PreparedImage(img).edges_near(np.array(pts), reach)
        x0, y0 = origin.astype(int)
        assert x0 <= min(p[0] for p in pts) - reach or x0 == 0
        np.testing.assert_array_equal(crop, full[y0 : y0 + crop.shape[0], x0 : x0 + crop.shape[1]])
        assert crop.shape[0] < full.shape[0]
