"""Column-wise DLO centreline corrector (DLO-WSL sec. 2.4): a compact CNN (imports only models).

Input: a batch of crops (B, 3, R, S) float32, normalised per crop (see `normalise_crops`), cut
around a labelled point and rotated by the local tangent so that the DLO runs vertically (crop row
axis = DLO tangent). Output: (B, S) logits, one per crop column: the (softmax) probability that
the column holds the DLO centreline at the centre row. `decode_columns` turns logits into a
sub-pixel column (soft-argmax around the peak) and a confidence (peak probability mass).
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch
from torch import nn
from torch.nn import functional as F

from models import checkpoints

if TYPE_CHECKING:
    from torch.ao.nn.intrinsic.quantized import ConvReLU2d

DEFAULT_WEIGHTS = Path(__file__).resolve().parent / "weights" / "corrector.pt"
MODEL_NAME = "dlolab-column-corrector"


@dataclasses.dataclass(frozen=True)
class CorrectorConfig:
    """Architecture and crop geometry of the corrector (stored in every checkpoint)."""

    crop_size: int = 48  # crop side in crop pixels (rows = along the DLO, cols = across)
    window_factor: float = 8.0  # source window side = clamp(window_factor * width_px)
    window_min_px: float = 32.0
    window_max_px: float = 192.0
    channels: tuple[int, ...] = (16, 32, 64, 96)
    version: int = 1
    # Rows kept around the centre row (along the DLO); 0 = crop_size (square crops). Fewer rows
    # cost proportionally less compute; the window still spans crop_size columns across.
    crop_rows: int = 0

    @property
    def rows(self) -> int:
        """Crop rows (along the DLO) the network sees."""
        return self.crop_rows or self.crop_size

    def window_px(self, width_px: Any) -> Any:
        """Source-image window side (px) for DLO width(s) `width_px` (px); floats or arrays."""
        w = width_px * self.window_factor
        try:
            return min(max(float(w), self.window_min_px), self.window_max_px)
        except TypeError:
            return w.clip(self.window_min_px, self.window_max_px)


def _conv_block(c_in: int, c_out: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
        nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class _Conv1dBlock(nn.Sequential):
    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__(
            nn.Conv1d(c_in, c_out, 3, padding=1, bias=False),
            nn.BatchNorm1d(c_out),
            nn.ReLU(inplace=True),
        )


def _downsample(f: torch.Tensor, training: bool) -> torch.Tensor:
    """2x2 max pooling (stride 2)."""
    if training:  # the op the weights were trained with
        return F.max_pool2d(f, 2)
    # inference: the same values from two element-wise maxima of strided views, 3-6x faster
    # than max_pool2d on channels-last bfloat16 activations
    h, w = f.shape[-2] // 2 * 2, f.shape[-1] // 2 * 2
    a = torch.maximum(f[:, :, 0:h:2, :w], f[:, :, 1:h:2, :w])
    return torch.maximum(a[..., 0::2], a[..., 1::2])


class Encoder(nn.ModuleList):
    """The 2D encoder: a conv block per scale, 2x2 max pooling between the scales."""

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, R, S) -> each scale's activations [(B, C_i, R / 2**i, S / 2**i)]."""
        out = []
        f = x
        for i, block in enumerate(self):
            if i > 0:
                f = _downsample(f, self.training)
            f = block(f)
            out.append(f)
        return out


class ColumnCorrector(nn.Module):
    """2D encoder (4 scales) -> row-attention pooling -> 1D decoder + skips -> (B, S) logits."""

    def __init__(self, config: CorrectorConfig) -> None:
        super().__init__()
        self.config = config
        ch = list(config.channels)
        self.enc = Encoder(_conv_block(c_in, c) for c_in, c in zip([3, *ch], ch, strict=False))
        # Per-scale row weights: which rows matter (centre rows most, learned), softmax over rows.
        self.row_logits = nn.ParameterList(
            [nn.Parameter(torch.zeros(config.rows // (2**i))) for i in range(len(ch))]
        )
        self.dec = nn.ModuleList()
        for i in range(len(ch) - 1, 0, -1):
            self.dec.append(_Conv1dBlock(ch[i] + ch[i - 1], ch[i - 1]))
        self.head = nn.Sequential(_Conv1dBlock(ch[0], ch[0]), nn.Conv1d(ch[0], 1, 1))

    def _pool_rows(self, f: torch.Tensor, i: int) -> torch.Tensor:
        """(B, C, H, W) -> (B, C, W): the rows' softmax-weighted sum (float32)."""
        w = torch.softmax(self.row_logits[i], dim=0)  # (H,)
        if self.training:  # the ops the shipped weights were trained with (bit-reproducible)
            return (f * w.view(1, 1, -1, 1)).sum(2)
        # inference: one (1, H) x (H, W*C) product per crop on the channels-last memory, same
        # result to float rounding and 3x faster than the broadcast product and sum
        b, c, h, wd = f.shape
        g = f.permute(0, 2, 3, 1).reshape(b, h, wd * c).to(w.dtype)
        return torch.matmul(w.view(1, 1, h), g).view(b, wd, c).permute(0, 2, 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, 3, R, S) normalised crops (R = config.rows) -> (B, S) column logits."""
        feats = [self._pool_rows(f, i) for i, f in enumerate(self.enc(x))]
        g = feats[-1]
        for j, block in enumerate(self.dec):
            skip = feats[-2 - j]
            g = F.interpolate(g, size=skip.shape[-1], mode="linear", align_corners=False)
            g = block(torch.cat([g, skip], dim=1))
        return self.head(g)[:, 0, :]


def build_corrector(config: CorrectorConfig | None = None) -> ColumnCorrector:
    """A fresh (randomly initialised) corrector network for `config` (default CorrectorConfig())."""
    config = config or CorrectorConfig()
    div = 2 ** (len(config.channels) - 1)
    if config.crop_size % div != 0 or config.rows % div != 0:
        raise ValueError(
            "config: crop_size and crop_rows must be divisible by 2**(len(channels) - 1)"
        )
    if config.rows > config.crop_size:
        raise ValueError("config: crop_rows must be <= crop_size")
    return ColumnCorrector(config)


def normalise_crops(crops: torch.Tensor) -> torch.Tensor:
    """(B, 3, R, S) float in [0, 255] -> per-crop per-channel zero-mean, std-scaled float32."""
    x = crops.float()
    mean = x.mean(dim=(2, 3), keepdim=True)
    std = x.std(dim=(1, 2, 3), keepdim=True).clamp_min(4.0)
    return (x - mean) / std


def decode_columns(logits: torch.Tensor, *, radius: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, S) logits -> (B,) sub-pixel column (crop px, 0 = first column), (B,) confidence [0, 1].

    Soft-argmax of the softmax in a +-radius window around the arg-max; the confidence is the
    probability mass in that window.
    """
    p = torch.softmax(logits.float(), dim=-1)
    s = p.shape[-1]
    idx = p.argmax(dim=-1)
    offs = torch.arange(-radius, radius + 1, device=p.device)
    cols = (idx[:, None] + offs[None, :]).clamp(0, s - 1)
    pw = torch.gather(p, 1, cols)
    # columns clamped at the border would be counted twice: mask them out
    valid = ((idx[:, None] + offs[None, :]) >= 0) & ((idx[:, None] + offs[None, :]) <= s - 1)
    pw = pw * valid
    mass = pw.sum(dim=-1)
    col = (pw * cols.float()).sum(dim=-1) / mass.clamp_min(1e-9)
    return col, mass


def save_checkpoint(
    net: ColumnCorrector, path: str | Path, *, manifest: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Save float16 weights + config to `path` (.pt) and a manifest JSON beside it; -> manifest."""
    state = {
        k: v.detach().cpu().half() if v.is_floating_point() else v.cpu()
        for k, v in net.state_dict().items()
    }
    return checkpoints.save_checkpoint(
        path,
        state,
        dataclasses.asdict(net.config),
        manifest=manifest,
        extra={"model_name": MODEL_NAME},
        info={
            "model_name": MODEL_NAME,
            "n_parameters": int(sum(p.numel() for p in net.parameters())),
        },
        sort_keys=True,
    )


def load_corrector(path: str | Path = DEFAULT_WEIGHTS) -> tuple[ColumnCorrector, dict[str, Any]]:
    """Load a checkpoint -> (net in eval mode, float32, CPU; manifest dict with weights_sha256)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"path: no corrector checkpoint at {path}")
    ck, manifest = checkpoints.load_checkpoint(path)
    cfg = dict(ck["config"])
    cfg["channels"] = tuple(cfg["channels"])
    net = build_corrector(CorrectorConfig(**cfg))
    net.load_state_dict(
        {k: v.float() if v.is_floating_point() else v for k, v in ck["state_dict"].items()}
    )
    net.eval()
    manifest.setdefault("model_name", ck.get("model_name", MODEL_NAME))
    return net, manifest


def fold_batchnorm(net: nn.Module) -> nn.Module:
    """An inference copy of `net` with every Conv -> BatchNorm pair folded into one conv.

    Same outputs in eval mode (to float rounding), fewer passes over the activations."""
    import copy

    from torch.nn.utils.fusion import fuse_conv_bn_eval

    folded = copy.deepcopy(net).eval()
    for module in folded.modules():
        if not isinstance(module, nn.Sequential):
            continue
        names = list(module._modules)
        for a, b in zip(names, names[1:], strict=False):
            conv, bn = module._modules[a], module._modules[b]
            if isinstance(conv, nn.Conv1d | nn.Conv2d) and isinstance(
                bn, nn.BatchNorm1d | nn.BatchNorm2d
            ):
                module._modules[a] = fuse_conv_bn_eval(conv, bn)
                module._modules[b] = nn.Identity()
    return folded


# ----------------------------------------------------------------------------- int8 encoder

# Activations are quantised to 0..127 (7 bits, `reduce_range`): x86 CPUs without VNNI sum
# pairs of uint8 x int8 products in int16, which 8-bit activations can overflow.
INT8_ACTIVATION_MAX = 127

# The int8 convs are packed for oneDNN: torch's default "x86" engine packs them for fbgemm on
# CPUs without AVX512-VNNI, and fbgemm ran this encoder 3x slower than oneDNN on a Zen 5 (18
# against 5.8 ms a batch of 64; 32 against 12 with both limited to AVX2).
INT8_ENGINE = "onednn"


@contextlib.contextmanager
def int8_engine() -> Iterator[None]:
    """torch's quantized engine set to INT8_ENGINE (where this build has it) for the block:
    the convs packed in it (and a trace frozen in it) run its kernels whatever the engine is
    later."""
    engines = torch.backends.quantized
    before = engines.engine
    if INT8_ENGINE in engines.supported_engines and before != INT8_ENGINE:
        engines.engine = INT8_ENGINE
    try:
        yield
    finally:
        if engines.engine != before:
            engines.engine = before


def _blocks(enc: Encoder) -> list[nn.Sequential]:
    """An encoder's conv blocks, one per scale (`_conv_block`'s; torch types the items of a
    ModuleList as Module)."""
    return cast(list[nn.Sequential], list(enc))


def _conv_relu_pairs(block: nn.Sequential) -> list[nn.Conv2d]:
    """The convs of a BatchNorm-folded conv block (Conv2d, Identity, ReLU, ...), each followed
    by a ReLU; ValueError for any other layout."""
    mods = [m for m in block if not isinstance(m, nn.Identity)]
    ok = len(mods) % 2 == 0 and all(
        isinstance(a, nn.Conv2d) and a.bias is not None and isinstance(b, nn.ReLU)
        for a, b in zip(mods[0::2], mods[1::2], strict=True)
    )
    if not ok:
        raise ValueError("enc: expected BatchNorm-folded blocks of Conv2d (with bias) + ReLU")
    return [m for m in mods[0::2] if isinstance(m, nn.Conv2d)]  # all of them (ok)


def int8_calibration(enc: Encoder, crops: torch.Tensor, *, batch: int = 512) -> dict[str, Any]:
    """A BatchNorm-folded float `Encoder` and normalised calibration crops (N, 3, R, S) ->
    the int8 quantisation parameters of its input and of each conv's (ReLU'd) output:
    {"input": [scale, zero_point], "convs": [[scale, zero_point], ...]} (per-tensor affine,
    uint8 0..INT8_ACTIVATION_MAX; each range chosen by torch's histogram observer, which
    minimises the quantisation error of the calibration values)."""
    from torch.ao.quantization.observer import HistogramObserver

    convs = [c for block in _blocks(enc) for c in _conv_relu_pairs(block)]

    def observer() -> HistogramObserver:
        return HistogramObserver(dtype=torch.quint8, quant_min=0, quant_max=INT8_ACTIVATION_MAX)

    obs_in, obs = observer(), [observer() for _ in convs]
    relus = [m for block in _blocks(enc) for m in block if isinstance(m, nn.ReLU)]
    hooks = [
        r.register_forward_hook(lambda _m, _i, out, o=o: o(out.detach().float()))
        for r, o in zip(relus, obs, strict=True)
    ]
    try:
        with torch.no_grad():
            enc = enc.eval()
            for b in range(0, len(crops), batch):
                x = crops[b : b + batch].float()
                obs_in(x)
                enc(x)
    finally:
        for h in hooks:
            h.remove()

    def qp(o: HistogramObserver) -> list[float | int]:
        scale, zp = o.calculate_qparams()
        return [float(scale), int(zp)]

    return {"input": qp(obs_in), "convs": [qp(o) for o in obs]}


class Int8Encoder(nn.Module):
    """An int8 copy of a BatchNorm-folded float `Encoder`: per-tensor uint8 activations
    (`int8_calibration`'s parameters), per-output-channel symmetric int8 weights, float32 bias.
    Returns each scale's activations as float32, as the float encoder does."""

    def __init__(self, enc: Encoder, qparams: dict[str, Any]) -> None:
        super().__init__()
        convs_per_block = [_conv_relu_pairs(block) for block in _blocks(enc)]
        params = [tuple(p) for p in qparams["convs"]]
        if sum(map(len, convs_per_block)) != len(params):
            raise ValueError("qparams: expected one [scale, zero_point] per conv of the encoder")
        self.in_scale, self.in_zero_point = float(qparams["input"][0]), int(qparams["input"][1])
        it = iter(params)
        self.blocks = nn.ModuleList()
        # (torch 2.13 marks the int8 modules' API deprecated)
        with warnings.catch_warnings(), int8_engine():
            warnings.simplefilter("ignore")
            for convs in convs_per_block:
                self.blocks.append(nn.Sequential(*(self._quantized(c, next(it)) for c in convs)))

    @staticmethod
    def _quantized(conv: nn.Conv2d, out_qparams: tuple[float, int]) -> nn.Module:
        """A float conv (+ ReLU) -> its int8 ConvReLU2d with output scale / zero point."""
        from torch.ao.nn.intrinsic.quantized import ConvReLU2d

        if conv.bias is None:  # (_conv_relu_pairs checked it has one)
            raise ValueError("enc: expected BatchNorm-folded blocks of Conv2d (with bias) + ReLU")
        q = ConvReLU2d(
            conv.in_channels,
            conv.out_channels,
            conv.kernel_size,
            stride=conv.stride,
            padding=conv.padding,
        )
        w = conv.weight.detach().float()
        w_scale = (w.abs().amax(dim=(1, 2, 3)) / 127.0).clamp_min(1e-12).double()
        qw = torch.quantize_per_channel(
            w, w_scale, torch.zeros(len(w_scale), dtype=torch.long), 0, torch.qint8
        )
        q.set_weight_bias(qw, conv.bias.detach().float())
        q.scale, q.zero_point = float(out_qparams[0]), int(out_qparams[1])
        return q

    def _out_qparams(self, i: int) -> tuple[float, int]:
        """Block i's output scale and zero point: its last ConvReLU2d's (`_quantized`'s)."""
        last = cast("ConvReLU2d", cast(nn.Sequential, self.blocks[i])[-1])
        return last.scale, last.zero_point

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        """(B, 3, R, S) float crops -> each scale's activations (float32), as `Encoder`."""
        q = torch.quantize_per_tensor(x.float(), self.in_scale, self.in_zero_point, torch.quint8)
        out: list[torch.Tensor] = []
        for i, block in enumerate(self.blocks):
            if i > 0:
                # 2x2 max pooling of the float copy, quantised again at its scale: the values
                # of the int8 max_pool2d (the quantisation is monotonic), 5x faster than it
                scale, zp = self._out_qparams(i - 1)
                q = torch.quantize_per_tensor(_downsample(out[-1], False), scale, zp, torch.quint8)
            q = block(q)
            out.append(q.dequantize())
        return out
