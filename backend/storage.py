"""Image bytes on disk, content-addressed by sha256 under the data dir."""

from __future__ import annotations

import hashlib
import os
import tempfile
from pathlib import Path
from typing import Any

from sqlalchemy import select


def store_bytes(images_dir: Path, data: bytes, *, suffix: str) -> tuple[str, str]:
    """Write bytes atomically; returns (storage_key, sha256). Same bytes share one file."""
    digest = hashlib.sha256(data).hexdigest()
    key = f"{digest[:2]}/{digest}{suffix}"
    path = images_dir / key
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".tmp-")
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    return key, digest


def read_bytes(images_dir: Path, key: str) -> bytes:
    """The stored bytes of a key."""
    return (images_dir / key).read_bytes()


def delete_project_files(images_dir: Path, keys: list[str], *, session: Any) -> None:
    """Remove files no image row references any more (after the rows are gone)."""
    from backend.orm import Image

    for key in set(keys):
        still_used = session.execute(
            select(Image.id).where(Image.storage_key == key).limit(1)
        ).first()
        if not still_used:
            try:
                (images_dir / key).unlink()
            except FileNotFoundError:
                pass
