"""The viewer process: a viser server on settings.viewer_host, one ClientView per browser tab,
tickets consumed from the websocket's request path, and a poll loop that redraws each tab's
picked scene when its version changes (about every POLL_S)."""

from __future__ import annotations

import contextlib
import gc
import io
import logging
import signal
import threading
import time
from typing import Any
from urllib.parse import unquote

from sqlalchemy.orm import Session, sessionmaker

from backend.ratelimit import LoginThrottle, RateLimiter
from backend.settings import Settings
from backend.viewer.client import ClientView, SignedIn
from backend.viewer.tickets import TICKET_PREFIX, consume_ticket

log = logging.getLogger("dlolab.viewer")

POLL_S = 1.0


class ViewerApp:
    """The viser server and its visitors. Nothing is put in the server's shared scene or GUI:
    each visitor's GUI and scene are their own, built once they sign in."""

    def __init__(
        self,
        settings: Settings,
        session_factory: sessionmaker[Session],
        *,
        host: str | None = None,
        port: int | None = None,
    ) -> None:
        import viser

        self.settings = settings
        self.session_factory = session_factory
        self.login_throttle = LoginThrottle(
            per_name=settings.rate_login_name_per_min,
            per_address=settings.rate_login_address_per_min,
        )
        self.failed_tokens = RateLimiter(settings.rate_login_address_per_min)
        with contextlib.redirect_stdout(io.StringIO()):  # viser's banner: the CLI prints the URL
            self.server = viser.ViserServer(
                host=host or settings.viewer_host,
                port=settings.viewer_port if port is None else port,
                label="dlolab 3D view",
                verbose=False,
            )
        self.server.scene.set_up_direction("+z")
        self._refuse_share_tunnels()
        self.views: dict[int, ClientView] = {}
        self._lock = threading.Lock()
        self.server.on_client_connect(self._connected)
        self.server.on_client_disconnect(self._disconnected)

    def _refuse_share_tunnels(self) -> None:
        """viser opens a public tunnel (share.viser.studio) to this server when any client,
        signed in or not, asks for a share URL: hide the button and drop those handlers, so
        that a loopback-bound view is never served to the internet from a browser click."""
        from viser import _messages

        self.server.gui.configure_theme(show_share_button=False, control_width="medium")
        ws = self.server._websock_server
        for message in (_messages.ShareUrlRequest, _messages.ShareUrlDisconnect):
            if message in ws._incoming_handlers:
                ws.unregister_handler(message)

    @property
    def port(self) -> int:
        """The port bound."""
        return int(self.server.get_port())

    def _connection(self, client_id: int) -> Any:
        """The websocket connection of a client (viser keeps it in its infra server)."""
        return self.server._websock_server._live_connections.get(client_id)

    def request_path(self, client_id: int) -> str:
        """The path the client's websocket asked for ('/' normally, '/ticket/<t>' from a link)."""
        conn = self._connection(client_id)
        request = getattr(conn, "request", None)
        return str(getattr(request, "path", "") or "/")

    def _address(self, client_id: int) -> str:
        conn = self._connection(client_id)
        remote = getattr(conn, "remote_address", None)
        return str(remote[0]) if remote else "unknown"

    def _connected(self, client: Any) -> None:
        view = ClientView(self, client, address=self._address(client.client_id))
        with self._lock:
            self.views[client.client_id] = view
        path = unquote(self.request_path(client.client_id).partition("?")[0])
        if path.startswith(TICKET_PREFIX):
            plain = path[len(TICKET_PREFIX) :].strip("/")
            with self.session_factory() as s:
                used = consume_ticket(s, plain)
            if used is None:
                view.show_sign_in("That link has expired or was used already: sign in.")
                return
            log.info(
                "viewer.sign_in client=%s user=%s via=ticket", client.client_id, used.principal.name
            )
            kind = "session" if used.session_id is not None else "project"
            object_id = used.session_id if used.session_id is not None else used.project_id
            view.sign_in(SignedIn(used.principal), open_kind=kind, open_id=object_id)
            return
        view.show_sign_in()

    def _disconnected(self, client: Any) -> None:
        with self._lock:
            view = self.views.pop(client.client_id, None)
        if view is not None:
            view.closed = True
            view.playing = False

    def poll_once(self) -> int:
        """Refresh every signed-in visitor's picked scene; returns how many redrew."""
        with self._lock:
            views = list(self.views.values())
        drew = 0
        for view in views:
            try:
                drew += bool(view.refresh())
            except Exception:  # noqa: BLE001 - one tab's failure must not stop the others
                log.exception("viewer.refresh_failed client=%s", view.client.client_id)
        return drew

    def stop(self) -> None:
        """Stop serving."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()


def run_viewer(
    settings: Settings, *, refresh_s: float = POLL_S, stop: threading.Event | None = None
) -> None:
    """Serve the 3D view on settings.viewer_host:viewer_port until `stop` is set (or, without
    `stop`, SIGINT/SIGTERM: a clean stop, no traceback)."""
    from backend.db import make_engine, make_session_factory

    if stop is None:
        stop = threading.Event()
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                signal.signal(signum, lambda *_: stop.set())
    app = ViewerApp(settings, make_session_factory(make_engine(settings)))
    gc.freeze()  # start-up's objects out of the collector's sight (as the API, backend.cli)
    log.info("viewer.started host=%s port=%s", settings.viewer_host, app.port)
    while not stop.is_set():
        t0 = time.monotonic()
        app.poll_once()
        stop.wait(max(0.05, refresh_s - (time.monotonic() - t0)))
    app.stop()
