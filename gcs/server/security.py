"""Who may talk to the station: an ASGI middleware in front of every HTTP and WebSocket request.

- Cross-origin writes are refused in every mode. A web page on another origin can make the
  browser POST to ``127.0.0.1`` (the classic attack on localhost APIs); browsers say where such a
  request comes from in ``Origin`` and ``Sec-Fetch-Site``, so a state-changing request (anything
  but GET, HEAD, OPTIONS) or a WebSocket handshake whose origin is not the station's own is
  answered 403. Requests without those headers (curl, scripts) are not from a browser page.
- Bound to loopback, only loopback ``Host`` names are served, so a DNS-rebinding page cannot
  pose as the station's origin.
- With a token (required when bound to a non-loopback address), every ``/api`` and ``/ws``
  request must carry it: ``Authorization: Bearer TOKEN`` or ``?token=TOKEN`` (browsers cannot
  set headers on a WebSocket). The dashboard's own files are served without it.
- Request bodies over ``MAX_BODY_BYTES`` are answered 413 before the app reads them, so that no
  one can make the station hold megabytes (the largest API body is a few hundred bytes).
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import secrets
import urllib.parse
from collections.abc import Awaitable, Callable

SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
PROTECTED_PREFIXES = ("/api", "/ws")
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
MAX_BODY_BYTES = 64 * 1024

Scope = dict
Receive = Callable[[], Awaitable[dict]]
Send = Callable[[dict], Awaitable[None]]


def is_loopback(host: str) -> bool:
    """Whether ``host`` (a name or an address) is this machine only."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def new_token() -> str:
    """A random token for a station bound to the network."""
    return secrets.token_urlsafe(24)


def _split_host(value: str) -> tuple[str, str]:
    """``host[:port]`` (IPv6 in brackets) → (host, port or ""); ("", "") when malformed."""
    try:
        parsed = urllib.parse.urlsplit("//" + value)
        return parsed.hostname or "", str(parsed.port or "")
    except ValueError:
        return "", ""


async def _respond(send: Send, status: int, reason: str) -> None:
    body = json.dumps({"detail": reason}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


class StationGuard:
    """The ASGI middleware.

    Args:
        app: the wrapped application.
        token: required on ``/api`` and ``/ws`` when not ``None``.
        loopback_only: the server is bound to loopback; refuse other ``Host`` names.
    """

    def __init__(self, app, token: str | None, loopback_only: bool) -> None:
        self._app = app
        self._token = token
        self._loopback_only = loopback_only

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self._app(scope, receive, send)
            return
        reason = self._refusal(scope)
        if reason is not None and scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": reason})
        elif reason is not None:
            status = 401 if reason.startswith("missing") or reason.startswith("wrong") else 403
            await _respond(send, status, reason)
        elif scope["type"] == "http" and scope.get("method", "GET") not in SAFE_METHODS:
            await self._with_body(scope, receive, send)
        else:
            await self._app(scope, receive, send)

    async def _with_body(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Read the body (up to ``MAX_BODY_BYTES``), then hand the request on, body replayed."""
        too_big = f"request body over {MAX_BODY_BYTES} bytes"
        length = dict(scope.get("headers", [])).get(b"content-length", b"")  # none when chunked
        if length.isdigit() and int(length) > MAX_BODY_BYTES:
            await _respond(send, 413, too_big)
            return
        chunks, size = [], 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                return  # the client went away
            chunks.append(message.get("body", b""))
            size += len(chunks[-1])
            if size > MAX_BODY_BYTES:
                await _respond(send, 413, too_big)
                return
            if not message.get("more_body", False):
                break
        replay = [{"type": "http.request", "body": b"".join(chunks), "more_body": False}]

        async def replayed() -> dict:
            return replay.pop() if replay else await receive()

        await self._app(scope, replayed, send)

    def _refusal(self, scope: Scope) -> str | None:
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        host_name, host_port = _split_host(host)
        if self._loopback_only and not is_loopback(host_name):
            return f"host {host!r} is not this station (it serves loopback only)"
        writes = scope["type"] == "websocket" or scope.get("method", "GET") not in SAFE_METHODS
        if writes:
            site = headers.get("sec-fetch-site")
            if site is not None and site not in ("same-origin", "none"):
                return f"cross-origin request refused (Sec-Fetch-Site: {site})"
            origin = headers.get("origin")
            if origin is not None and not self._same_origin(origin, host_name, host_port):
                return f"cross-origin request refused (Origin: {origin})"
        if self._token is not None and scope["path"].startswith(PROTECTED_PREFIXES):
            given = self._given_token(headers, scope)
            if given is None:
                return "missing token: send Authorization: Bearer TOKEN or ?token=TOKEN"
            if not hmac.compare_digest(given.encode(), self._token.encode()):
                return "wrong token"
        return None

    @staticmethod
    def _same_origin(origin: str, host_name: str, host_port: str) -> bool:
        parsed = urllib.parse.urlsplit(origin)
        if parsed.scheme not in ("http", "https") or parsed.hostname is None:
            return False
        port = str(parsed.port or (443 if parsed.scheme == "https" else 80))
        return parsed.hostname.lower() == host_name.lower() and port == (host_port or "80")

    @staticmethod
    def _given_token(headers: dict[str, str], scope: Scope) -> str | None:
        auth = headers.get("authorization", "")
        if auth.lower().startswith("bearer "):
            return auth[7:].strip()
        query = urllib.parse.parse_qs(scope.get("query_string", b"").decode("latin-1"))
        values = query.get("token")
        return values[0] if values else None
