"""Writing a section into a weights file's manifest (the JSON file beside it)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_section(
    weights: Path, weights_sha256: str, key: str, section: dict[str, Any], *, sort_keys: bool
) -> Path:
    """Set `key` of the manifest beside `weights` to `section` -> the manifest's path. Refused
    (SystemExit) where the manifest names other weights than those loaded (`weights_sha256`)."""
    path = Path(weights).with_suffix(".json")
    manifest = json.loads(path.read_text())
    if manifest.get("weights_sha256") != weights_sha256:
        raise SystemExit(f"{path}: its weights_sha256 is not that of {weights}")
    manifest[key] = section
    path.write_text(json.dumps(manifest, indent=2, sort_keys=sort_keys))
    return path


def portable_path(path: str | Path) -> str:
    """A path as a manifest records it: relative to the working directory where it lies inside
    it, else its last two parts (a shipped manifest names no folder of the machine it ran on)."""
    p = Path(path).resolve()
    try:
        return str(p.relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(Path(*p.parts[-2:]))
