"""The network's precision and form: int8 / bfloat16 encoders, the frozen TorchScript trace."""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from models.corrector import (
    DEFAULT_WEIGHTS,
    ColumnCorrector,
    CorrectorConfig,
    Int8Encoder,
    decode_columns,
    int8_engine,
)
from workers.hardware import corrector_precision, cpu_has_native_bf16

from .crops import crops_to_tensor

__all__ = ["freeze", "int8_agrees", "set_precision", "shipped_precision"]


class _Frozen:
    """A frozen TorchScript module run by the plain interpreter: the profiling executor's
    first calls per batch shape cost 3-5x a call (161 ms at batch 64, against 48 ms with
    `optimized_execution(False)`), and it made later calls no faster."""

    def __init__(self, module: torch.jit.ScriptModule) -> None:
        self.module = module

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        with torch.jit.optimized_execution(False):
            return self.module(x)


def set_precision(net, manifest: dict[str, Any], dtype: str):
    """Put `net`'s 2D encoder (nearly all the compute) in the precision `dtype` asks for
    ("float32", "bfloat16", "int8" or "auto": `corrector_precision`; int8 needs the manifest's
    "int8" calibration) -> (precision, the network's input torch dtype, the float encoder
    where int8 runs, else None). auto falls back from int8 kernels that fail or disagree
    (`int8_agrees`); an explicit int8 raises. The row-pooled features, the 1D decoder and the
    logits stay float32 (in full bfloat16 the rounded logits move some ambiguous peaks)."""
    precision = corrector_precision(dtype, int8_calibrated=isinstance(manifest.get("int8"), dict))
    # the network's input dtype (int8: float32, quantised inside the encoder)
    tdtype = torch.bfloat16 if precision == "bfloat16" else torch.float32
    if precision != "int8":
        getattr(net, "enc", net).to(tdtype)
        return precision, tdtype, None
    float_enc = net.enc  # (int8 modules do not pickle: `CnnCorrector.__getstate__`)
    try:
        net.enc = Int8Encoder(float_enc, manifest["int8"])
        works = int8_agrees(net, float_enc)
    except (RuntimeError, NotImplementedError):  # no int8 kernels here after all
        if dtype != "auto":
            raise
        works = False
    if dtype == "auto" and not works:
        # a CPU whose int8 kernels fail or misbehave: the next precision auto takes
        precision = "bfloat16" if cpu_has_native_bf16() else "float32"
        tdtype = getattr(torch, precision)
        net.enc = float_enc.to(tdtype)
        return precision, tdtype, None
    return precision, tdtype, float_enc


@torch.inference_mode()
def int8_agrees(net, float_enc, tol_crop_px: float = 0.3) -> bool:
    """Whether `net`'s int8 encoder finds the centre columns of 8 plain bands (dark on light,
    3-8 px wide, across the crop) where the float32 one does, within tol_crop_px (the
    shipped network: within 0.04). A ~6 ms check that this CPU's int8 kernels work."""
    cfg = net.config
    j = np.arange(cfg.crop_size)
    centres = np.linspace(0.3, 0.7, 8) * (cfg.crop_size - 1)
    widths = np.array([3, 4, 5, 6, 7, 8, 5, 4])
    a = np.clip(widths[:, None] / 2 + 0.5 - np.abs(j[None, :] - centres[:, None]), 0, 1)
    crops = np.broadcast_to((200 - 150 * a)[:, None, :, None], (8, cfg.rows, cfg.crop_size, 3))
    x = crops_to_tensor(crops.astype(np.uint8)).contiguous(memory_format=torch.channels_last)
    cols_int8, conf = decode_columns(net(x))
    int8_enc, net.enc = net.enc, float_enc
    try:
        cols_float, _ = decode_columns(net(x))
    finally:
        net.enc = int8_enc
    return bool(((cols_int8 - cols_float).abs() < tol_crop_px).all() and (conf > 0.5).all())


def freeze(
    net, config: CorrectorConfig, dtype: torch.dtype, frozen: bool
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The network's forward: with `frozen`, a frozen TorchScript trace of the column
    corrector (its modules' Python dispatch gone, the row weights' softmax folded into
    constants: 8-14 % faster a batch of 64 on an AVX-512 Xeon, the same logits to the bit
    on float32, tested); else, and for networks that are not a `ColumnCorrector`, the
    module itself."""
    if not (frozen and isinstance(net, ColumnCorrector)):
        return net
    cfg = config
    example = torch.zeros((8, 3, cfg.rows, cfg.crop_size), dtype=dtype)
    example = example.contiguous(memory_format=torch.channels_last)
    try:
        # torch 2.13 marks torch.jit.trace deprecated (torch is pinned; torch.export ran
        # the same network only ~4 % faster than the module and took 1.8 s to export);
        # an int8 encoder's convs stay packed for its engine (`int8_engine`)
        with warnings.catch_warnings(), torch.no_grad(), int8_engine():
            warnings.simplefilter("ignore", DeprecationWarning)
            traced = torch.jit.trace(net, example, check_trace=False)
            return _Frozen(torch.jit.freeze(traced.eval()))
    except Exception:  # pragma: no cover - a torch without TorchScript: the module
        return net


def shipped_precision(dtype: str = "auto") -> str:
    """The precision `load_default_corrector(dtype=dtype)` chooses for the shipped weights'
    encoder on this CPU (`corrector_precision`), without loading them; its load-time int8
    check (`int8_agrees`) may still fall back (the job's `network_dtype` says)."""
    man_path = DEFAULT_WEIGHTS.with_suffix(".json")
    try:
        calibrated = isinstance(json.loads(man_path.read_text()).get("int8"), dict)
    except (OSError, ValueError):
        calibrated = False
    return corrector_precision(dtype, int8_calibrated=calibrated)
