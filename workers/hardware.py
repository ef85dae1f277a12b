"""This CPU's instruction sets, and the precision the networks run in on it."""

from __future__ import annotations

import torch


def cpu_info() -> tuple[str, set[str]]:
    """(model name, ISA flags) of this CPU from /proc/cpuinfo (its first core; ("", set())
    where there is none: not Linux)."""
    model, flags = "", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    model = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
                    break
    except OSError:
        pass
    return model, flags


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively (AVX512-BF16 or AMX): there matrix products
    run ~2-4x faster in bfloat16; elsewhere bfloat16 is emulated and slower than float32."""
    flags = cpu_info()[1]
    if "avx512_bf16" not in flags and "amx_bf16" not in flags:
        return False
    try:  # and this torch build's oneDNN uses it
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def inference_dtype(choice: str = "auto") -> torch.dtype:
    """A network's inference dtype for "float32", "bfloat16" or "auto" (bfloat16 where the CPU
    has native bfloat16, else float32). The corrector's encoder in bfloat16 moves the decoded
    columns by 0.0014 crop px on average (max 0.03) against float32, its validation error
    unchanged (1.504 px mean, 0.180 px median); the dynamics network's hidden layers in
    bfloat16 move its predictions by 0.08 mm on average (`workers.planning.model.NeuralModel`)."""
    if choice == "auto":
        return torch.bfloat16 if cpu_has_native_bf16() else torch.float32
    dtypes = {"float32": torch.float32, "bfloat16": torch.bfloat16}
    if choice not in dtypes:
        raise ValueError(f"dtype: expected auto, float32 or bfloat16, got {choice!r}")
    return dtypes[choice]


def cpu_has_int8_engine() -> bool:
    """Whether this torch build runs int8 convolutions on this CPU with oneDNN (AVX2 or
    newer; `models.corrector.INT8_ENGINE`)."""
    return "onednn" in torch.backends.quantized.supported_engines and "avx2" in cpu_info()[1]


def cpu_has_int8_linear() -> bool:
    """Whether this torch build multiplies int8 Linear layers on this CPU with its x86 engine
    (fbgemm or oneDNN, AVX2 or newer; `workers.planning.model.with_int8_hidden_layers`)."""
    engines = torch.backends.quantized.supported_engines
    return ("x86" in engines or "fbgemm" in engines) and "avx2" in cpu_info()[1]


DYNAMICS_PRECISIONS = ("auto", "float32", "bfloat16", "int8")


def dynamics_precision(choice: str = "auto", *, int8_calibrated: bool = True) -> str:
    """The planning network's precision for calls without a gradient, for `choice` ("auto",
    "float32", "bfloat16", "int8"): auto = bfloat16 where the CPU has it natively, else int8
    where it has torch's x86 int8 engine (`cpu_has_int8_linear`) and the weights an int8
    calibration (`int8_calibrated`), else float32. On a Zen 5 EPYC, one thread, a batch of 1024
    (the machine's speed swings by hour): float32 75 000-115 000 samples/s, int8 about 1.8x
    that, bfloat16 181 000-299 000."""
    if choice not in DYNAMICS_PRECISIONS:
        raise ValueError(f"dtype: expected one of {', '.join(DYNAMICS_PRECISIONS)}, got {choice!r}")
    if choice == "int8" and not int8_calibrated:
        raise ValueError("dtype: int8 needs the weights' int8 calibration (manifest key 'int8')")
    if choice != "auto":
        return choice
    if cpu_has_native_bf16():
        return "bfloat16"
    return "int8" if int8_calibrated and cpu_has_int8_linear() else "float32"


CORRECTOR_PRECISIONS = ("auto", "float32", "bfloat16", "int8")


def corrector_precision(choice: str = "auto", *, int8_calibrated: bool = True) -> str:
    """The corrector encoder's precision for `choice` ("auto", "float32", "bfloat16", "int8").

    auto: bfloat16 on CPUs with AMX (its tile units multiply bfloat16; torch's int8 convs do
    not use them); else int8 where this CPU has torch's int8 engine and the weights an int8
    calibration (`int8_calibrated`); else bfloat16 where the CPU has it natively; else float32.
    On a Zen 5 EPYC (AVX512-BF16 and VNNI) a batch of 64 crops took 8.4 / 6.1 / 5.2 ms in
    float32 / bfloat16 / int8 (the columns 0.0014 / 0.02 crop px from float32's on average)."""
    if choice not in CORRECTOR_PRECISIONS:
        raise ValueError(
            f"dtype: expected one of {', '.join(CORRECTOR_PRECISIONS)}, got {choice!r}"
        )
    if choice == "int8" and not int8_calibrated:
        raise ValueError("dtype: int8 needs the weights' int8 calibration (manifest key 'int8')")
    if choice != "auto":
        return choice
    native_bf16 = cpu_has_native_bf16()
    if native_bf16 and "amx_bf16" in cpu_info()[1]:
        return "bfloat16"
    if int8_calibrated and cpu_has_int8_engine():
        return "int8"
    return "bfloat16" if native_bf16 else "float32"
