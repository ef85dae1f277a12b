"""Model checkpoints: a state dict + config in a .pt file, a JSON manifest beside it (same stem).

The .pt file holds ``{"config": dict, "state_dict": {name: tensor}, **extra}``; the manifest holds
the caller's fields plus ``config``, ``weights_file``, ``weights_bytes`` and the sha256 of the .pt
bytes (``weights_sha256``), which `load_checkpoint` verifies. Used by models.corrector and
models.dynamics (their shipped files in models/weights/ are in this format).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import torch


def file_sha256(path: str | Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def save_checkpoint(
    path: str | Path,
    state_dict: dict[str, torch.Tensor],
    config: dict[str, Any],
    *,
    manifest: dict[str, Any] | None = None,
    extra: dict[str, Any] | None = None,
    info: dict[str, Any] | None = None,
    sort_keys: bool = False,
) -> dict[str, Any]:
    """Write `path` (.pt: config, state_dict, `extra` entries) and its manifest (.json) -> manifest.

    The manifest is `manifest` (the caller's record: data, metrics ...) updated with `info`
    (model-specific fields such as the model name), the config, the file name, its size in bytes
    and its sha256. `sort_keys` orders the JSON keys (each model keeps its own layout)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    torch.save({"config": config, "state_dict": state_dict, **(extra or {})}, path)
    man = dict(manifest or {})
    man.update(info or {})
    man.update(
        {
            "config": config,
            "weights_file": path.name,
            "weights_bytes": path.stat().st_size,
            "weights_sha256": file_sha256(path),
        }
    )
    path.with_suffix(".json").write_text(json.dumps(man, indent=2, sort_keys=sort_keys))
    return man


def load_checkpoint(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """Read `path` -> (the .pt contents {"config", "state_dict", ...}, manifest dict).

    CPU tensors, weights_only unpickling. The manifest ({} when there is no .json) gets the
    file's own "weights_sha256"; ValueError where the manifest names another sha256."""
    path = Path(path)
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    mpath = path.with_suffix(".json")
    manifest = json.loads(mpath.read_text()) if mpath.is_file() else {}
    sha = file_sha256(path)
    if manifest.get("weights_sha256") not in (None, sha):
        raise ValueError(f"weights {path} do not match the sha256 in {mpath}")
    manifest["weights_sha256"] = sha
    return ckpt, manifest
