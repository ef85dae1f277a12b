"""One visitor of the 3D view: sign-in modal, pickers, layers, step slider and play, the
clicked image's panel, and that visitor's own scene (nothing is drawn in the server's shared
scope, so a visitor who has not signed in sees nothing)."""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any, Protocol

from sqlalchemy.orm import Session, sessionmaker

from backend.auth import Principal, authenticate
from backend.errors import ServiceError
from backend.ratelimit import LoginThrottle, RateLimiter
from backend.settings import Settings
from backend.viewer import data
from backend.viewer.elements import (
    DEFAULT_LAYERS,
    LAYERS,
    SESSION_LAYERS,
    build_elements,
    legend_markdown,
    motion_elements,
    view_pose,
)
from backend.viewer.painter import Painter


class ViewerHost(Protocol):
    """What a tab's view needs of the server that holds it (backend.viewer.server.ViewerApp):
    its settings, database sessions and the limits on failed sign-ins, shared by every tab."""

    settings: Settings
    session_factory: sessionmaker[Session]
    failed_tokens: RateLimiter
    login_throttle: LoginThrottle


log = logging.getLogger("dlolab.viewer")

NONE = "(none)"
# "play" shows a step's motion in at most this long, at most this many frames
PLAY_S = 3.0
PLAY_FRAMES = 60


@dataclass
class SignedIn:
    """Who a visitor signed in as, and with what (a token is checked again on every poll, so a
    revoked or expired one signs the visitor out)."""

    principal: Principal
    token: str | None = None


class ClientView:
    """The GUI and scene of one connected browser tab."""

    def __init__(self, app: ViewerHost, client: Any, *, address: str) -> None:
        self.app = app
        self.client = client
        self.address = address
        self.lock = threading.RLock()
        self.signed: SignedIn | None = None
        self.choice: data.Choice | None = None
        self.layers: set[str] = set(DEFAULT_LAYERS)
        self.step: int | None = None
        self.version: str | None = None
        self.scene: dict[str, Any] | None = None
        self.painter = Painter(client.scene, thumbnails=self._thumbnails, on_pick=self._picked)
        self.modal: Any = None
        self.gui: list[Any] = []
        self.controls: dict[str, Any] = {}
        self.choices: dict[str, data.Choice] = {}
        self.playing = False
        self.closed = False
        # how long a repaint may spend texturing frustums before the next poll goes on
        self.thumbnail_budget_s = 1.5
        # set while the server assigns GUI values itself (viser calls on_update for those too)
        self.quiet = False

    # --- sign-in --------------------------------------------------------------------------

    def show_sign_in(self, message: str = "") -> None:
        """The modal: an API token, or a user name and password. Nothing else is shown."""
        gui = self.client.gui
        with self.lock:
            self._close_modal()
            self.modal = gui.add_modal("Sign in to the dlolab 3D view")
            with self.modal:
                if message:
                    gui.add_markdown(f"**{message}**")
                gui.add_markdown("Sign in with an API token, or with your user name and password.")
                token = gui.add_text("API token", "")
                by_token = gui.add_button("Sign in with token")
                gui.add_divider()
                name = gui.add_text("User name", "")
                password = gui.add_text("Password", "")
                by_password = gui.add_button("Sign in")

            @by_token.on_click
            def _(_: Any) -> None:
                value = token.value.strip()
                token.value = ""
                self._try_token(value)

            @by_password.on_click
            def _(_: Any) -> None:
                n, p = name.value.strip(), password.value
                password.value = ""
                self._try_password(n, p)

    def _close_modal(self) -> None:
        if self.modal is not None:
            try:
                self.modal.close()
            except Exception:  # noqa: BLE001 - the client may be gone
                pass
            self.modal = None

    def _try_token(self, token: str) -> None:
        wait = self.app.failed_tokens.take(self.address) if token else 0.0
        if wait > 0:
            self.show_sign_in(f"Too many failed attempts: try again in {wait:.0f} s.")
            return
        principal = None
        if token:
            try:
                with self.app.session_factory.begin() as s:
                    principal = authenticate(s, token, admin_token=self.app.settings.admin_token)
            except ServiceError:  # revoked or expired
                principal = None
        if principal is None:
            self.show_sign_in("That token was not accepted.")
            return
        self.app.failed_tokens.give_back(self.address)
        log.info(
            "viewer.sign_in client=%s user=%s via=token", self.client.client_id, principal.name
        )
        self.sign_in(SignedIn(principal, token=token))

    def _try_password(self, name: str, password: str) -> None:
        throttle = self.app.login_throttle
        wait = throttle.attempt(name, self.address)
        if wait > 0:
            self.show_sign_in(f"Too many failed attempts: try again in {wait:.0f} s.")
            return
        with self.app.session_factory() as s:
            from backend.auth import principal_from_password

            principal = principal_from_password(s, name, password) if name else None
        if principal is None:
            self.show_sign_in("Wrong user name or password.")
            return
        throttle.succeeded(name, self.address)
        log.info("viewer.sign_in client=%s user=%s via=password", self.client.client_id, name)
        self.sign_in(SignedIn(principal))

    def sign_in(
        self, signed: SignedIn, *, open_kind: str | None = None, open_id: int | None = None
    ) -> None:
        """Show the signed-in GUI, then open a project or session when given one."""
        with self.lock:
            self.signed = signed
            self._close_modal()
            self._build_gui()
        if open_kind and open_id is not None:
            self.open(open_kind, open_id)

    def sign_out(self, message: str = "Signed out.") -> None:
        """Forget the principal, remove everything drawn and shown, show the modal again."""
        with self.lock:
            self.signed = None
            self.choice = None
            self.scene = None
            self.version = None
            self.playing = False
            self.painter.clear()
            for handle in reversed(self.gui):
                try:
                    handle.remove()
                except Exception:  # noqa: BLE001 - already gone with its folder
                    pass
            self.gui.clear()
            self.controls.clear()
        if not self.closed:
            self.show_sign_in(message)

    # --- GUI ------------------------------------------------------------------------------

    def _build_gui(self) -> None:
        assert self.signed is not None
        gui = self.client.gui
        p = self.signed.principal
        with self.app.session_factory() as s:
            projects = data.visible_projects(s, p)
            sessions = data.visible_sessions(s, p)
        self.choices = {c.label: c for c in projects + sessions}
        folder = gui.add_folder("dlolab 3D view")
        self.gui.append(folder)
        with folder:
            who = gui.add_markdown(f"Signed in as **{p.name}** ({p.role})")
            out = gui.add_button("Sign out", color="gray")
            project = gui.add_dropdown(
                "Project", [NONE] + [c.label for c in projects], initial_value=NONE
            )
            session = gui.add_dropdown(
                "Planning session", [NONE] + [c.label for c in sessions], initial_value=NONE
            )
            status = gui.add_markdown("Pick a project or a planning session.")
        layers = gui.add_folder("Layers")
        self.gui.append(layers)
        with layers:
            boxes = {
                key: gui.add_checkbox(text, initial_value=key in self.layers)
                for key, text in LAYERS.items()
            }
        step_folder = gui.add_folder("Planning step", visible=False)
        self.gui.append(step_folder)
        with step_folder:
            slider = gui.add_slider("Step", min=0, max=1, step=1, initial_value=0, disabled=True)
            play = gui.add_button("Play the step's motion", disabled=True)
        legend_folder = gui.add_folder("Legend")
        self.gui.append(legend_folder)
        with legend_folder:
            legend = gui.add_markdown(legend_markdown(None))
        image_folder = gui.add_folder("Image", visible=False)
        self.gui.append(image_folder)
        with image_folder:
            image_md = gui.add_markdown("")
        self.controls = {
            "who": who,
            "project": project,
            "session": session,
            "status": status,
            "slider": slider,
            "play": play,
            "legend": legend,
            "step_folder": step_folder,
            **{f"layer:{key}": box for key, box in boxes.items()},
            "image_folder": image_folder,
            "image_md": image_md,
            "image": None,
        }

        out.on_click(lambda _: self.sign_out())

        @project.on_update
        def _(_: Any) -> None:
            if self.quiet:
                return
            c = self.choices.get(project.value)
            if c is not None:
                self._set("session", value=NONE)
                self.open(c.kind, c.id)
            elif session.value == NONE:
                self.close_scene()

        @session.on_update
        def _(_: Any) -> None:
            if self.quiet:
                return
            c = self.choices.get(session.value)
            if c is not None:
                self._set("project", value=NONE)
                self.open(c.kind, c.id)
            elif project.value == NONE:
                self.close_scene()

        for key, box in boxes.items():
            box.on_update(lambda _, key=key, box=box: self._toggle(key, bool(box.value)))

        @slider.on_update
        def _(_: Any) -> None:
            if self.quiet:
                return
            steps = (self.scene or {}).get("steps") or []
            k = int(slider.value)
            if 0 <= k < len(steps):
                self.step = int(steps[k]["index"])
                self.repaint()

        play.on_click(lambda _: self.play())

    def _set(self, key: str, **values: Any) -> None:
        handle = self.controls.get(key)
        if handle is None:
            return
        quiet, self.quiet = self.quiet, True
        try:
            for attr, value in values.items():
                setattr(handle, attr, value)
        finally:
            self.quiet = quiet

    def _toggle(self, key: str, on: bool) -> None:
        (self.layers.add if on else self.layers.discard)(key)
        self.repaint()

    # --- scenes ---------------------------------------------------------------------------

    def open(self, kind: str, object_id: int) -> None:
        """Open a project or session the principal may see (else say it is not there)."""
        with self.lock:
            if self.signed is None:
                return
            self.choice = data.Choice(kind, object_id, "")
            self.version = None
            self.step = None
            for label, c in self.choices.items():
                if c.kind == kind and c.id == object_id:
                    self._set("project" if kind == "project" else "session", value=label)
            self._set("image_folder", visible=False)
        self.refresh()

    def close_scene(self) -> None:
        """Nothing picked: nothing drawn."""
        with self.lock:
            self.choice = None
            self.scene = None
            self.version = None
            self.painter.clear()
            self._set("status", content="Pick a project or a planning session.")

    def refresh(self, *, force: bool = False) -> bool:
        """Poll the picked scene's version; on a change load it and draw the difference.
        Returns whether it drew."""
        with self.lock:
            if self.signed is None or self.choice is None or self.playing:
                return False
            choice, signed = self.choice, self.signed
            try:
                with self.app.session_factory.begin() as s:
                    if signed.token is not None:
                        again = authenticate(
                            s, signed.token, admin_token=self.app.settings.admin_token
                        )
                        if again is None:
                            raise ServiceError("token no longer accepted")
                        signed.principal = again
                    elif not data.still_valid(s, signed.principal):
                        raise ServiceError("user gone")
            except ServiceError:
                self.sign_out("Your sign-in is no longer valid: sign in again.")
                return False
            with self.app.session_factory() as s:
                try:
                    version = data.scene_version(s, choice.kind, choice.id)
                    if version == self.version and not force:
                        return False
                    scene = data.load_scene(s, signed.principal, choice.kind, choice.id)
                except ServiceError:
                    self.scene = None
                    self.painter.clear()
                    self._set("status", content=f"{choice.kind} {choice.id}: not found.")
                    return False
            first = self.version is None
            self.scene = scene
            self.version = version
            self._after_load()
            if first:
                self._frame_camera()
            self.repaint()
            return True

    def _frame_camera(self) -> None:
        """Point the visitor's camera at the scene just opened (z up)."""
        camera = getattr(self.client, "camera", None)
        if camera is None or self.scene is None:
            return
        position, look_at = view_pose(self.scene)
        try:
            camera.up_direction = (0.0, 0.0, 1.0)
            camera.position = tuple(float(x) for x in position)
            camera.look_at = tuple(float(x) for x in look_at)
        except (ValueError, AttributeError):  # a camera not yet reported by the browser
            pass

    def _after_load(self) -> None:
        scene = self.scene or {}
        kind = scene.get("kind", "project")
        self._set("legend", content=legend_markdown(kind))
        for key in LAYERS:
            shown = key in SESSION_LAYERS if kind == "session" else key != "planning"
            self._set(f"layer:{key}", visible=shown)
        if kind == "session":
            steps = scene.get("steps") or []
            n = len(steps)
            if self.step is None and n:
                self.step = int(steps[-1]["index"])
            idx = [int(s["index"]) for s in steps]
            self._set("slider", max=max(1, n - 1), disabled=n < 2)
            if self.step in idx:
                self._set("slider", value=idx.index(self.step))
            self._set("play", disabled=not n)
            self._set("step_folder", visible=True)
            name = (scene.get("session") or {}).get("name", "")
            self._set("status", content=f"Session **{name}**: {n} steps.")
        else:
            self._set("step_folder", visible=False)
            name = (scene.get("project") or {}).get("name", "")
            self._set(
                "status",
                content=f"Project **{name}**: {len(scene.get('frustums') or [])} posed images, "
                f"{len(scene.get('instances') or [])} instances. Click a frustum for its image.",
            )

    def repaint(self) -> None:
        """Draw the loaded scene with the current layers and step (no database)."""
        with self.lock:
            if self.signed is None or self.scene is None:
                return
            elements = build_elements(self.scene, self.layers, step=self.step)
            with self.client.atomic():
                self.painter.draw(elements)
            self.client.flush()
            self.painter.fill_thumbnails(budget_s=self.thumbnail_budget_s)

    def _thumbnails(self, image_ids: list[int]) -> dict[int, Any]:
        if self.signed is None or self.choice is None or self.choice.kind != "project":
            return {}
        with self.app.session_factory() as s:
            return data.thumbnails(
                s,
                self.signed.principal,
                self.app.settings,
                project_id=self.choice.id,
                image_ids=image_ids,
            )

    # --- clicks and play ------------------------------------------------------------------

    def _picked(self, _client: Any, image_id: Any) -> None:
        """A frustum was clicked: show its image with its masks, and its link in the web app."""
        if not isinstance(image_id, int) or self.signed is None or self.choice is None:
            return
        frustum = next(
            (f for f in (self.scene or {}).get("frustums") or [] if int(f["image_id"]) == image_id),
            None,
        )
        if frustum is None:
            return
        try:
            with self.app.session_factory() as s:
                rgb, n = data.image_panel(
                    s,
                    self.signed.principal,
                    self.app.settings,
                    project_id=self.choice.id,
                    image_id=image_id,
                    colors=self._instance_colors(),
                )
        except (ServiceError, ValueError):
            return
        ref = frustum.get("refined") or None
        lines = [f"**{frustum.get('file_name', '')}** (image {image_id}), {n} masks"]
        if ref:
            lines.append(
                f"refined pose: {float(ref.get('correction_mm', 0)):.1f} mm, "
                f"{float(ref.get('correction_deg', 0)):.2f} deg"
            )
        if frustum.get("app_url"):
            lines.append(f"[Open in the web app]({self._app_link(str(frustum['app_url']))})")
        with self.lock:
            folder = self.controls.get("image_folder")
            if folder is None:
                return
            self._set("image_md", content="  \n".join(lines))
            old = self.controls.get("image")
            if old is not None:
                old.image = rgb
            else:
                with folder:
                    self.controls["image"] = self.client.gui.add_image(rgb, format="jpeg")
            folder.visible = True
            folder.expand_by_default = True

    def _instance_colors(self) -> dict[int, tuple[int, int, int]]:
        """Each instance's colour in the loaded scene (its masks are drawn in it)."""
        out: dict[int, tuple[int, int, int]] = {}
        for inst in (self.scene or {}).get("instances") or []:
            r, g, b = (int(c) for c in (inst.get("color") or (200, 60, 60))[:3])
            out[int(inst["id"])] = (r, g, b)
        return out

    def _app_link(self, url: str) -> str:
        """The web app's address for a scene's app_url (relative to the app's root)."""
        if url.startswith(("http://", "https://")):
            return url
        return f"{self.app.settings.public_app_url}/{url.lstrip('/')}"

    def play(self) -> None:
        """Animate the picked step's motion frames over the scene, then draw the step again."""
        with self.lock:
            if self.signed is None or self.choice is None or self.choice.kind != "session":
                return
            if self.playing or self.scene is None or self.step is None:
                return
            with self.app.session_factory() as s:
                motion = data.load_motion(s, self.signed.principal, self.choice.id, self.step)
            if not motion or not motion.get("frames"):
                self._set("status", content=f"Step {self.step} has no action to play.")
                return
            self.playing = True
            base = build_elements(self.scene, self.layers, step=self.step)
        frames = list(motion["frames"])
        every = max(1, len(frames) // PLAY_FRAMES)
        shown = frames[::every] + ([frames[-1]] if (len(frames) - 1) % every else [])
        pause = min(PLAY_S / max(1, len(shown)), float(motion.get("dt", 0.02)) * every)

        def run() -> None:
            try:
                for frame in shown:
                    with self.lock:
                        if not self.playing or self.signed is None:
                            return
                        self.painter.draw({**base, **motion_elements(frame)})
                    self.client.flush()
                    time.sleep(pause)
                time.sleep(0.5)
            finally:
                with self.lock:
                    self.playing = False
                self.repaint()

        threading.Thread(
            target=run, name=f"viewer-play-{self.client.client_id}", daemon=True
        ).start()
