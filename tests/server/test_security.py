"""Who may talk to the station: token, cross-origin refusal, DNS rebinding, body size.

Against real stations: the shared loopback one and one bound to ``0.0.0.0`` without ``--token``
(which must generate a token, print it and require it). :class:`StationGuard` is also driven
directly as the ASGI middleware it is, for the cases a real socket cannot produce here.
"""

from __future__ import annotations

import asyncio
import json

import httpx
import pytest
import websockets
from websockets.exceptions import InvalidStatus

from gcs.eval.station import ServeProcess
from gcs.server.security import MAX_BODY_BYTES, StationGuard, is_loopback

EVIL = "http://evil.example"


# ------------------------------------------------------------------------------------------------
# is_loopback


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "[::1]", "127.0.0.2", "127.255.255.254"])
def test_loopback_hosts(host):
    assert is_loopback(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.1", "10.0.0.1", "8.8.8.8", "fe80::1", "", "example.com",
                                  "localhost.evil.example", "127.0.0.1.nip.io", "evil.example", "127.0.0.1:80",
                                  "LOCALHOST.", "1270.0.0.1"])
def test_other_hosts_are_not_loopback(host):
    assert not is_loopback(host)


# ------------------------------------------------------------------------------------------------
# The loopback station: no token, but cross-origin writes and foreign Host names refused


@pytest.mark.parametrize("headers", [
    {"Origin": EVIL},
    {"Origin": "null"},  # sandboxed iframes, file:// pages
    {"Origin": "http://127.0.0.1:1"},  # another local web server is another origin
    {"Origin": "https://127.0.0.1"},
    {"Sec-Fetch-Site": "cross-site"},
    {"Sec-Fetch-Site": "same-site"},
    {"Origin": EVIL, "Sec-Fetch-Site": "cross-site"},
])
@pytest.mark.parametrize("path", ["/api/commands/takeoff", "/api/commands/emergency", "/api/commands/move"])
def test_cross_origin_posts_are_refused_on_loopback(api, headers, path):
    response = api.post(path, headers=headers, json={"yaw": 0.1} if path.endswith("move") else None)
    assert response.status_code == 403
    assert "cross-origin" in response.json()["detail"]


def test_cross_origin_laser_put_changes_nothing(api):
    before = api.get("/api/config/laser").json()
    response = api.put("/api/config/laser", headers={"Origin": EVIL}, json=dict(before, baseline_m=0.5))
    assert response.status_code == 403
    assert api.get("/api/config/laser").json() == before


def test_same_origin_posts_are_served(api, station):
    for headers in ({"Origin": station.base_url, "Sec-Fetch-Site": "same-origin"},
                    {"Origin": f"http://localhost:{station.port}", "Host": f"localhost:{station.port}"},
                    {"Sec-Fetch-Site": "none"}, {}):
        assert api.post("/api/commands/hover", headers=headers).status_code in (200, 409), headers


def test_cross_origin_reads_get_no_cors_grant(api):
    response = api.get("/api/status", headers={"Origin": EVIL, "Sec-Fetch-Site": "cross-site"})
    assert response.status_code == 200  # a page may send it, but the browser will not let it read it
    assert "access-control-allow-origin" not in response.headers
    preflight = api.options("/api/commands/takeoff", headers={
        "Origin": EVIL, "Access-Control-Request-Method": "POST", "Access-Control-Request-Headers": "content-type"})
    assert "access-control-allow-origin" not in preflight.headers


@pytest.mark.parametrize("host", ["evil.example", "evil.example:80", "127.0.0.1.evil.example", "localhost.evil.example",
                                  "192.168.1.1", "0.0.0.0", ""])
@pytest.mark.parametrize("path", ["/api/status", "/", "/index.html"])
def test_foreign_host_names_are_refused_on_loopback(api, host, path):
    response = api.get(path, headers={"Host": host})
    assert response.status_code in (400, 403)  # uvicorn answers 400 itself to an empty Host


def test_websocket_with_a_foreign_origin_is_refused(station):
    async def run() -> None:
        for path in ("/ws/video", "/ws/telemetry"):
            for origin in (EVIL, "null", "http://127.0.0.1:1"):
                with pytest.raises(InvalidStatus) as refused:
                    async with websockets.connect(f"{station.ws_url}{path}", origin=origin):
                        pass
                assert refused.value.response.status_code == 403
            with pytest.raises(InvalidStatus):
                async with websockets.connect(f"{station.ws_url}{path}", additional_headers={"Host": "evil.example"}):
                    pass
            async with websockets.connect(f"{station.ws_url}{path}", origin=station.base_url, max_size=2**23) as ws:
                await asyncio.wait_for(ws.recv(), 10.0)  # its own origin is served

    asyncio.run(run())


# ------------------------------------------------------------------------------------------------
# Bound to 0.0.0.0: a generated token, required on /api and /ws


def test_a_network_station_prints_a_generated_token(network_station: ServeProcess):
    token = network_station.token
    assert token is not None and len(token) >= 24
    output = network_station.output()
    assert f"needs the token {token}" in output
    assert f"?token={token}" in output


@pytest.fixture(scope="module")
def net(network_station: ServeProcess):
    with httpx.Client(base_url=network_station.base_url, timeout=10.0) as client:
        yield client


def test_a_network_station_refuses_requests_without_its_token(net, network_station):
    token = network_station.token
    for request in (lambda **kw: net.get("/api/status", **kw), lambda **kw: net.post("/api/commands/hover", **kw),
                    lambda **kw: net.get("/api/config/laser", **kw)):
        assert request().status_code == 401
        assert request(headers={"Authorization": "Bearer wrong"}).status_code == 401
        assert request(headers={"Authorization": f"Basic {token}"}).status_code == 401
        assert request(params={"token": token[:-1]}).status_code == 401
        assert request(headers={"Authorization": f"Bearer {token}"}).status_code == 200
        assert request(params={"token": token}).status_code == 200
    assert "token" in net.get("/api/status").json()["detail"]


@pytest.mark.parametrize("path", ["/./api/status", "//api/status", "/api/status/", "/%61pi/status", "/api//status",
                                  "/api/../api/status", "/ws/../api/status", "/API/status", "/api%2fstatus"])
def test_path_tricks_do_not_get_past_the_token(net, path):
    response = net.get(path, follow_redirects=True)
    assert response.status_code in (401, 404), response.text[:200]
    assert "flight_state" not in response.text


def test_a_network_station_serves_any_host_name_with_the_token(net, network_station):
    auth = network_station.headers()
    for host in ("127.0.0.1", f"127.0.0.1:{network_station.port}", "drone-laptop.lan:8000", "192.168.1.20"):
        assert net.get("/api/status", headers={**auth, "Host": host}).status_code == 200, host


def test_the_token_does_not_excuse_a_cross_origin_post(net, network_station):
    auth = network_station.headers()
    assert net.post("/api/commands/takeoff", headers={**auth, "Origin": EVIL}).status_code == 403
    assert net.post("/api/commands/takeoff", headers={**auth, "Sec-Fetch-Site": "cross-site"}).status_code == 403


def test_the_dashboard_files_need_no_token(net):
    page = net.get("/")
    assert page.status_code == 200 and "<html" in page.text.lower()
    assert net.get("/index.html").status_code == 200
    assert net.get("/openapi.json").status_code == 200


def test_websockets_need_the_token(network_station: ServeProcess):
    url, token = network_station.ws_url, network_station.token

    async def run() -> None:
        for path in ("/ws/video", "/ws/telemetry"):
            for query in ("", "?token=wrong"):
                with pytest.raises(InvalidStatus) as refused:
                    async with websockets.connect(f"{url}{path}{query}"):
                        pass
                assert refused.value.response.status_code == 403
            async with websockets.connect(f"{url}{path}?token={token}", max_size=2**23) as ws:
                await asyncio.wait_for(ws.recv(), 10.0)
            async with websockets.connect(f"{url}{path}", max_size=2**23,
                                          additional_headers=network_station.headers()) as ws:
                await asyncio.wait_for(ws.recv(), 10.0)
            with pytest.raises(InvalidStatus):
                async with websockets.connect(f"{url}{path}?token={token}", origin=EVIL):
                    pass

    asyncio.run(run())


# ------------------------------------------------------------------------------------------------
# StationGuard as ASGI middleware


class _Recorder:
    """The innermost ASGI app: answers 200 with the body it read."""

    def __init__(self) -> None:
        self.calls = 0

    async def __call__(self, scope, receive, send) -> None:
        self.calls += 1
        body = b""
        while True:
            message = await receive()
            body += message.get("body", b"")
            if not message.get("more_body"):
                break
        await send({"type": "http.response.start", "status": 200, "headers": []})
        await send({"type": "http.response.body", "body": body})


def _call(guard: StationGuard, *, method="GET", path="/api/status", headers=(), query=b"", body_chunks=(b"",)):
    """One HTTP request through ``guard``: (status, body)."""
    scope = {"type": "http", "method": method, "path": path, "query_string": query,
             "headers": [(k.lower().encode(), v.encode()) for k, v in headers]}
    incoming = [{"type": "http.request", "body": chunk, "more_body": k < len(body_chunks) - 1}
                for k, chunk in enumerate(body_chunks)]
    sent = []

    async def receive():
        return incoming.pop(0) if incoming else {"type": "http.disconnect"}

    async def send(message):
        sent.append(message)

    asyncio.run(guard(scope, receive, send))
    return sent[0]["status"], b"".join(m.get("body", b"") for m in sent[1:])


def test_guard_with_a_given_token_on_the_network():
    app = _Recorder()
    guard = StationGuard(app, token="s3cret", loopback_only=False)
    host = ("Host", "127.0.0.1:8000")
    assert _call(guard, headers=[host])[0] == 401
    assert _call(guard, headers=[host, ("Authorization", "Bearer s3cret")])[0] == 200
    assert _call(guard, headers=[host, ("Authorization", "bearer  s3cret ")])[0] == 200
    assert _call(guard, headers=[host], query=b"token=s3cret")[0] == 200
    assert _call(guard, headers=[host], query=b"token=s3cre")[0] == 401
    assert _call(guard, headers=[("Host", "[::1]:8000")], query=b"token=s3cret")[0] == 200
    assert _call(guard, path="/app.js", headers=[host])[0] == 200
    assert app.calls == 5


def test_guard_on_loopback_checks_host_and_origin():
    guard = StationGuard(_Recorder(), token=None, loopback_only=True)
    assert _call(guard, headers=[("Host", "[::1]:8000")])[0] == 200
    assert _call(guard, headers=[("Host", "localhost")])[0] == 200
    assert _call(guard, headers=[("Host", "[::1")])[0] == 403
    assert _call(guard, method="POST", headers=[("Host", "localhost:8000"), ("Origin", "http://localhost:8000")])[0] == 200
    assert _call(guard, method="POST", headers=[("Host", "localhost"), ("Origin", "http://localhost")])[0] == 200
    assert _call(guard, method="POST", headers=[("Host", "localhost:8000"), ("Origin", "http://localhost")])[0] == 403
    assert _call(guard, method="POST", headers=[("Host", "localhost:8000"), ("Origin", "javascript:alert(1)")])[0] == 403


def test_guard_refuses_oversized_bodies_before_the_app_reads_them():
    app = _Recorder()
    guard = StationGuard(app, token=None, loopback_only=True)
    host = ("Host", "127.0.0.1")
    too_big = str(MAX_BODY_BYTES + 1)
    status, body = _call(guard, method="POST", headers=[host, ("Content-Length", too_big)])
    assert status == 413 and "body" in json.loads(body)["detail"]
    chunk = b"x" * 4096
    chunks = [chunk] * (MAX_BODY_BYTES // len(chunk) + 1)
    assert _call(guard, method="POST", headers=[host], body_chunks=chunks)[0] == 413
    assert app.calls == 0
    fits = [chunk] * (MAX_BODY_BYTES // len(chunk))
    assert _call(guard, method="POST", headers=[host], body_chunks=fits) == (200, b"".join(fits))
