"""`make bench`: the figures the issues name, as JSON (never asserted in tests).

One module per area (`bench.label_job`, `bench.labeling`, `bench.corrector`, `bench.multiview`,
`bench.dynamics`, `bench.planning`, `bench.planning_learning`, `bench.perception`, `bench.load`,
`bench.label_fanout`, `bench.scene`, `bench.viewer`, `bench.masks_vs_grabcut`,
`bench.segmenter`); this runner names the
machine and runs the sections."""

from __future__ import annotations

import argparse
import json
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.label_job import LABEL_VARIANTS, bench_correct_request, bench_label_job

ISA_LIMITS = ("ONEDNN_MAX_CPU_ISA", "ATEN_CPU_CAPABILITY", "OPENCV_CPU_DISABLE")


def machine() -> dict[str, Any]:
    """What ran the bench: its figures swing with the CPU (the precision the corrector's
    encoder runs in, `workers.hardware`; the dynamics section names its network's) and its
    cores. `isa_limits` names the variables set that keep oneDNN, torch's own kernels or
    OpenCV below this CPU's instruction sets (`ONEDNN_MAX_CPU_ISA=AVX2
    ATEN_CPU_CAPABILITY=avx2` measures an AVX2-only CPU's kernels on a newer one);
    `aten_capability` is what torch's kernels run at."""
    import os
    import platform

    import torch

    from backend.settings import Settings
    from workers.hardware import cpu_info, dynamics_precision
    from workers.labeling.correction import shipped_precision
    from workers.labeling.threads import available_cores

    settings = Settings()
    model, flags = cpu_info()
    return {
        "cpu": model or platform.processor() or platform.machine(),
        "cores": available_cores(),
        "isa": [
            f
            for f in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "avx512_bf16", "amx_bf16")
            if f in flags
        ],
        "python": platform.python_version(),
        "torch": torch.__version__,
        "corrector_dtype": shipped_precision(settings.corrector_dtype),
        "dynamics_dtype": dynamics_precision(settings.dynamics_dtype),
        "aten_capability": torch.backends.cpu.get_cpu_capability(),
        "isa_limits": {k: os.environ[k] for k in ISA_LIMITS if os.environ.get(k)},
    }


def _corrector_dtype() -> str:
    """DLOLAB_CORRECTOR_DTYPE (the settings'): every section's corrector runs in it."""
    from backend.settings import Settings

    return Settings().corrector_dtype


def _dynamics_dtype() -> str:
    """DLOLAB_DYNAMICS_DTYPE (the settings'): the planning sections' network runs in it."""
    from backend.settings import Settings

    return Settings().dynamics_dtype


def _sections() -> dict[str, Callable[[], dict[str, Any]]]:
    def labeling() -> dict[str, Any]:
        from bench.labeling import bench

        return bench()

    def corrector() -> dict[str, Any]:
        from bench.corrector import bench
        from workers.labeling.correction import CorrectorOptions, load_default_corrector

        options = CorrectorOptions(dtype=_corrector_dtype())
        return bench(corrector=load_default_corrector(options=options))

    def multiview() -> dict[str, Any]:
        from bench.multiview import bench_multiview

        # 70000-70004 is the bench's seed range; 71000-71004 a second unseen range, reported
        # beside it (no parameter was chosen on it)
        dtype = _corrector_dtype()
        out = bench_multiview(dtype=dtype)
        second = bench_multiview(seeds=(71000, 71001, 71002, 71003, 71004), dtype=dtype)
        out["second_seed_range"] = {k: v for k, v in second.items() if k.startswith("iou")}
        out["second_seed_range"]["seeds"] = second["seeds"]
        return out

    def dynamics() -> dict[str, Any]:
        from bench.dynamics import bench

        return bench(dtype=_dynamics_dtype())

    def planning() -> dict[str, Any]:
        from bench.planning import bench

        return bench(dtype=_dynamics_dtype())

    def planning_learning() -> dict[str, Any]:
        from bench.planning_learning import bench

        return bench()

    def perception() -> dict[str, Any]:
        from bench.perception import bench

        return bench()

    def label_job() -> dict[str, Any]:
        out = bench_label_job()
        # a longer recording: the refinement's CNN still looks at 8 views, the polish at all
        out["recording_of_48_views"] = bench_label_job(
            n_views=48, variants=LABEL_VARIANTS[-1:], repeats=2
        )
        out["correct_request"] = bench_correct_request()
        return out

    def load() -> dict[str, Any]:
        from bench.load import bench

        return bench()

    def label_fanout() -> dict[str, Any]:
        from bench.label_fanout import bench_label_fanout

        return bench_label_fanout()

    def scene() -> dict[str, Any]:
        from bench.scene import bench

        return bench()

    def viewer() -> dict[str, Any]:
        from bench.viewer import bench

        return bench()

    def masks_vs_grabcut() -> dict[str, Any]:
        from bench.masks_vs_grabcut import bench

        return bench()

    def segmenter() -> dict[str, Any]:
        from bench.segmenter import bench

        return bench()

    return {
        "label_job": label_job,
        "labeling": labeling,
        "corrector": corrector,
        "multiview": multiview,
        "dynamics": dynamics,
        "planning": planning,
        "planning_learning": planning_learning,
        "perception": perception,
        "load": load,
        "label_fanout": label_fanout,
        "scene": scene,
        "viewer": viewer,
        "masks_vs_grabcut": masks_vs_grabcut,
        "segmenter": segmenter,
    }


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark sections and print one JSON document."""
    sections = _sections()
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--only", default=",".join(sections), help="comma-separated sections")
    parser.add_argument("--out", type=Path, default=Path("var/bench.json"))
    args = parser.parse_args(argv)
    names = [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in sections]
    if unknown or not names:
        parser.error(
            f"--only: unknown section(s) {', '.join(unknown) or '(none given)'}; "
            f"expected some of {', '.join(sections)}"
        )
    results: dict[str, Any] = {"machine": machine()}
    for name in names:
        t0 = time.perf_counter()
        print(f"bench: {name} ...", file=sys.stderr, flush=True)
        try:
            results[name] = sections[name]()
        except Exception as exc:  # noqa: BLE001 - one failing section must not hide the others
            traceback.print_exc()
            results[name] = {"error": f"{type(exc).__name__}: {exc}"}
        results[name]["bench_seconds"] = round(time.perf_counter() - t0, 1)
        print(json.dumps({name: results[name]}, default=float), file=sys.stderr, flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(results, indent=2, default=float))
    print(json.dumps(results, indent=2, default=float))
    return 0
