"""Who may talk to the workbench: the server's own origin, with the per-launch token (Jupyter-style).

Threat model: the server binds 127.0.0.1 by default, and any web page the operator opens can try
`ws://127.0.0.1:PORT`. Browsers always send `Origin` on a websocket handshake, so a websocket whose
Origin is not this server's own page (or whose `Host` is not one of this server's names: DNS
rebinding) is refused with HTTP 403 before viser sees it. On top of that every request, page or
websocket, must carry the launch's random token: `?token=...` in the URL printed at start (the page
then gets it as a cookie, named per port so two servers on one host do not clash, and the websocket
the page opens carries that cookie). `mocpp serve --no-token` drops the token, never the Origin check.

viser 1.1.1 (pinned) gives no hook for its handshake: it passes its own `process_request` (which
serves the page) to `websockets.asyncio.server.serve` inside its server thread. `guarded_server`
wraps that one call while the ViserServer starts (a module lock keeps two starts apart) and fails
closed, refusing to run, if viser stops calling it.
"""

from __future__ import annotations

import contextlib
import hmac
import http
import io
import secrets
import threading
from collections.abc import Callable, Iterator
from http.cookies import CookieError, SimpleCookie
from typing import Any
from urllib.parse import parse_qs, urlsplit

import viser
import websockets.asyncio.server
from websockets.datastructures import Headers
from websockets.http11 import Request, Response

WILDCARD_HOSTS = ("0.0.0.0", "::", "")
REFUSED_PAGE = (
    "mocpp workbench: this address needs the token printed by `mocpp serve` "
    "(open the whole URL, with ?token=...).\n"
)
_PATCH_LOCK = threading.Lock()


def _header(headers: Headers, name: str) -> str | None:
    """The header's single value; None when absent or sent more than once (ambiguous: refuse)."""
    values = headers.get_all(name)
    return values[0].strip() if len(values) == 1 else None


class ConnectionGuard:
    """Decides, per HTTP request or websocket handshake, whether it comes from this server's page."""

    def __init__(self, host: str, token: str | None) -> None:
        self.host = host
        self.token = token
        self.port = 0  # set once bound
        self.refused = 0  # handshakes and page loads refused (tests and logs)

    @staticmethod
    def new_token() -> str:
        return secrets.token_urlsafe(24)

    @property
    def cookie_name(self) -> str:
        return f"mocpp-token-{self.port}"

    def hostnames(self) -> set[str] | None:
        """Names a browser may use for this server; None = any (bound to every interface)."""
        if self.host in WILDCARD_HOSTS:
            return None
        return {"127.0.0.1", "localhost", "[::1]", self.host.lower(), f"[{self.host.lower()}]"}

    def _host_ok(self, host_header: str | None) -> bool:
        if not host_header:
            return False
        parts = urlsplit(f"//{host_header}")
        try:
            port = parts.port or 80
        except ValueError:
            return False
        name = (parts.hostname or "").lower()
        if ":" in name:
            name = f"[{name}]"
        allowed = self.hostnames()
        return port == self.port and (allowed is None or name in allowed)

    def _token_ok(self, request: Request) -> tuple[bool, bool]:
        """(token accepted, came in the query: set the cookie)."""
        if self.token is None:
            return True, False
        query = parse_qs(urlsplit(request.path).query).get("token", [])
        if len(query) == 1 and hmac.compare_digest(query[0].encode(), self.token.encode()):
            return True, True
        for raw in request.headers.get_all("Cookie"):
            cookie = SimpleCookie()
            with contextlib.suppress(CookieError):
                cookie.load(raw)
            morsel = cookie.get(self.cookie_name)
            if morsel is not None and hmac.compare_digest(morsel.value.encode(), self.token.encode()):
                return True, False
        return False, False

    def check(self, request: Request) -> tuple[str | None, bool]:
        """(why refused or None, set the token cookie on the response)."""
        host = _header(request.headers, "Host")
        if not self._host_ok(host):
            return "unknown Host", False
        upgrade = (_header(request.headers, "Upgrade") or "").lower() == "websocket"
        if upgrade:
            origin = _header(request.headers, "Origin")
            if origin is None or origin.lower() != f"http://{host}".lower():
                return "cross-origin websocket", False
        ok, from_query = self._token_ok(request)
        if not ok:
            return "missing or wrong token", False
        return None, from_query and not upgrade

    def wrap(self, inner: Callable[[Any, Request], Any] | None) -> Callable[[Any, Request], Any]:
        """viser's process_request behind this guard (refuse first, then serve; set the cookie)."""

        def process_request(connection: Any, request: Request) -> Response | None:
            reason, set_cookie = self.check(request)
            if reason is not None:
                self.refused += 1
                response = connection.respond(http.HTTPStatus.FORBIDDEN, REFUSED_PAGE)
                response.headers["X-Mocpp-Refused"] = reason
                return response
            response = inner(connection, request) if inner is not None else None
            if response is not None and set_cookie and self.token is not None:
                response.headers["Set-Cookie"] = (
                    f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"
                )
            return response

        return process_request


@contextlib.contextmanager
def _serve_guarded(guard: ConnectionGuard, used: list[bool]) -> Iterator[None]:
    original = websockets.asyncio.server.serve

    def serve(handler: Any, *args: Any, process_request: Any = None, **kwargs: Any) -> Any:
        used.append(True)
        return original(handler, *args, process_request=guard.wrap(process_request), **kwargs)

    websockets.asyncio.server.serve = serve  # type: ignore[assignment, misc]
    try:
        yield
    finally:
        websockets.asyncio.server.serve = original  # type: ignore[misc]


def guarded_server(host: str, port: int, guard: ConnectionGuard, verbose: bool = False) -> viser.ViserServer:
    """A ViserServer whose every connection passes `guard` (or RuntimeError: nothing unguarded runs)."""
    used: list[bool] = []
    # viser prints its own address panel (without the token) whatever `verbose` says: keep it quiet
    quiet = contextlib.nullcontext() if verbose else contextlib.redirect_stdout(io.StringIO())
    with _PATCH_LOCK, _serve_guarded(guard, used), quiet:
        server = viser.ViserServer(host=host, port=port, verbose=verbose)
    if not used:
        server.stop()
        raise RuntimeError(
            "viser did not start through websockets.asyncio.server.serve: connections unguarded"
        )
    guard.port = server.get_port()
    return server
