"""Elements (backend.viewer.elements) onto one viser scene: add new, draw changed, remove gone.

A `Painter` keeps what it drew (name -> digest and handle) for one scene API, a client's own
(`client.scene`) in the view, or a server's in the bench. Textured frustums are drawn bare
first and get their thumbnail in `fill_thumbnails`, so a first draw does not wait for image
decoding.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from backend.viewer.elements import Diff, Element, diff

Thumbnails = Callable[[list[int]], dict[int, np.ndarray]]
Pick = Callable[[Any, Any], None]


def _polyline_segments(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    return np.stack([p[:-1], p[1:]], 1)


def nearest_on_ray(origin: Any, direction: Any, positions: np.ndarray) -> int | None:
    """The index of the position nearest a click ray (in front of its origin), or None."""
    if len(positions) == 0:
        return None
    o = np.asarray(origin, dtype=float)
    d = np.asarray(direction, dtype=float)
    d = d / max(float(np.linalg.norm(d)), 1e-12)
    rel = np.asarray(positions, dtype=float) - o
    along = rel @ d
    perp = np.linalg.norm(rel - along[:, None] * d, axis=1)
    perp[along <= 0] = np.inf
    i = int(np.argmin(perp))
    return i if np.isfinite(perp[i]) else None


class Painter:
    """Draws element maps onto one viser SceneApi, sending only the difference each time."""

    def __init__(
        self,
        scene_api: Any,
        *,
        thumbnails: Thumbnails | None = None,
        on_pick: Pick | None = None,
    ) -> None:
        self.scene = scene_api
        self.thumbnails = thumbnails
        self.on_pick = on_pick
        self.drawn: dict[str, str] = {}
        self.handles: dict[str, Any] = {}
        self.elements: dict[str, Element] = {}
        self.pending_thumbnails: dict[str, Element] = {}

    def draw(self, elements: Mapping[str, Element]) -> Diff:
        """Make the scene show `elements`: remove the gone, add the new, redraw the changed."""
        d = diff(self.drawn, elements)
        for name in d.removed:
            self._remove(name)
        for name in d.added + d.updated:
            el = elements[name]
            self._add(name, el)
            self.drawn[name] = el.digest
            self.elements[name] = el
        return d

    def clear(self) -> None:
        """Remove everything this painter drew."""
        for name in list(self.drawn):
            self._remove(name)

    def _remove(self, name: str) -> None:
        handle = self.handles.pop(name, None)
        self.drawn.pop(name, None)
        self.elements.pop(name, None)
        self.pending_thumbnails.pop(name, None)
        if handle is not None:
            try:
                handle.remove()
            except Exception:  # noqa: BLE001 - already gone with a parent or a closed client
                pass

    def fill_thumbnails(self, *, budget_s: float = 2.0) -> int:
        """Texture the frustums drawn bare, until `budget_s` is spent; returns how many."""
        if self.thumbnails is None or not self.pending_thumbnails or budget_s <= 0:
            return 0
        t0 = time.perf_counter()
        done = 0
        names = list(self.pending_thumbnails)
        for k in range(0, len(names), 10):
            batch = names[k : k + 10]
            ids = [int(self.pending_thumbnails[n].meta["thumbnail"]) for n in batch]
            images = self.thumbnails(ids)
            for name, image_id in zip(batch, ids, strict=True):
                el = self.pending_thumbnails.pop(name, None)
                if el is None or name not in self.drawn:
                    continue
                image = images.get(image_id)
                if image is not None:
                    self._add(name, el, image=image)
                    done += 1
            if time.perf_counter() - t0 > budget_s:
                break
        return done

    def _clickable(self, handle: Any, el: Element) -> None:
        ids = el.meta.get("click_ids")
        if not ids or self.on_pick is None:
            return
        positions = el.args.get("batched_positions")
        if positions is None:
            positions = np.asarray([el.args.get("position", (0.0, 0.0, 0.0))])
        on_pick = self.on_pick

        def clicked(event: Any) -> None:
            i = getattr(event, "instance_index", None)
            if i is None or not 0 <= int(i) < len(ids):
                i = nearest_on_ray(event.ray_origin, event.ray_direction, positions)
            if i is not None:
                on_pick(event.client, ids[int(i)])

        handle.on_click(clicked)

    def _add(self, name: str, el: Element, *, image: np.ndarray | None = None) -> None:
        a = el.args
        s = self.scene
        k = el.kind
        if k == "box":
            h = s.add_box(
                name,
                color=a["color"],
                dimensions=a["dimensions"],
                position=a["position"],
                opacity=a.get("opacity"),
            )
        elif k == "grid":
            h = s.add_grid(
                name,
                width=a["width"],
                height=a["height"],
                cell_size=a["cell_size"],
                section_size=a["cell_size"] * 4,
                position=a["position"],
            )
        elif k == "frame":
            h = s.add_frame(
                name,
                axes_length=a["axes_length"],
                axes_radius=a["axes_radius"],
                wxyz=a["wxyz"],
                position=a["position"],
            )
            if el.meta.get("label"):
                s.add_label(name + "/label", el.meta["label"], position=(0.0, 0.0, 0.01))
        elif k == "batched_mesh":
            h = s.add_batched_meshes_simple(
                name,
                vertices=a["vertices"],
                faces=a["faces"],
                batched_wxyzs=a["batched_wxyzs"],
                batched_positions=a["batched_positions"],
                batched_scales=a["batched_scales"],
                batched_colors=a["color"],
                opacity=a.get("opacity"),
                side="double",
                cast_shadow=False,
                receive_shadow=False,
                lod="off",
            )
        elif k == "segments":
            h = s.add_line_segments(
                name,
                points=a["points"],
                colors=a["color"],
                thickness=a.get("thickness", 2.0),
                thickness_units="screen",
            )
        elif k == "line":
            h = s.add_line_segments(
                name,
                points=_polyline_segments(a["points"]),
                colors=a["color"],
                thickness=a.get("thickness", 2.0),
                thickness_units="screen",
            )
        elif k == "frustum":
            if image is None and el.meta.get("thumbnail") is not None:
                self.pending_thumbnails[name] = el
            h = s.add_camera_frustum(
                name,
                fov=a["fov"],
                aspect=a["aspect"],
                scale=a["scale"],
                color=a["color"],
                image=image,
                format="jpeg",
                jpeg_quality=80,
                wxyz=a["wxyz"],
                position=a["position"],
                thickness=1.5,
                thickness_units="screen",
            )
        elif k == "label":
            h = s.add_label(name, a["text"], position=a["position"])
        elif k == "points":
            h = s.add_point_cloud(
                name,
                points=np.asarray(a["points"], dtype=np.float32),
                colors=a["color"],
                point_size=a.get("point_size", 0.005),
                point_shape="circle",
            )
        elif k == "mesh":
            h = s.add_mesh_simple(
                name,
                vertices=a["vertices"],
                faces=a["faces"],
                color=a["color"],
                opacity=a.get("opacity"),
            )
        elif k == "arrow":
            h = s.add_arrows(
                name,
                points=np.asarray(a["points"], dtype=np.float32),
                colors=a["color"],
                shaft_radius=0.002,
                head_radius=0.006,
                head_length=0.012,
            )
        else:
            raise ValueError(f"unknown element kind {k!r} ({name})")
        self.handles[name] = h
        self._clickable(h, el)
