"""The demo project `make run` seeds so a new user sees images, instances and masks at once."""

from __future__ import annotations

import logging

from backend.settings import Settings

log = logging.getLogger("dlolab.demo")


def seed_demo(settings: Settings) -> None:
    """Create the demo project once (filled in by the labelling and planning issues)."""
    log.info("demo.skip (no demo content yet)")
