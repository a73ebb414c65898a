"""The wizard's door, tried as an attacker would: real HTTP requests against a running wizard server.

A page the operator opens elsewhere (a foreign ``Origin``, a ``text/plain`` POST that needs no CORS
preflight, a DNS-rebinding ``Host``) must not change anything; every state-changing request needs
the per-run token; malformed requests (``Content-Length: -1``, a huge one, JSON nested 30k deep)
get a 4xx with one line, not a parked thread or a traceback; idle connections time out and their
number is bounded while a normal request still gets through; the camera name cannot leave ``-o``.
"""

import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import pytest

from panocal.wizard.server import WizardServer
from panocal.wizard.session import synthetic_session

SIZE = 160


def _token(server) -> str:
    return getattr(server, "token", "")


def _request(server, method, path, *, host=None, headers=None, body=None, timeout=5.0):
    """One request over a fresh connection; ``host`` forges the Host header. Returns (status, headers, body)."""
    port = server.server_address[1]
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        conn.putrequest(method, path, skip_host=True, skip_accept_encoding=True)
        conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
        for k, v in (headers or {}).items():
            conn.putheader(k, v)
        if body is not None and "Content-Length" not in (headers or {}):
            conn.putheader("Content-Length", str(len(body)))
        conn.endheaders(body)
        r = conn.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        conn.close()


def _post(server, path, obj=None, *, token=None, ctype="application/json", **kw):
    headers = {"Content-Type": ctype, **kw.pop("headers", {})}
    tok = _token(server) if token is None else token
    if tok:
        headers["X-Panocal-Token"] = tok
    return _request(server, "POST", path, headers=headers, body=json.dumps(obj or {}).encode(), **kw)


def _get(server, path, **kw):
    headers = {"X-Panocal-Token": _token(server), **kw.pop("headers", {})}
    return _request(server, "GET", path, headers=headers, **kw)


def _one_line_error(body: bytes) -> str:
    j = json.loads(body)
    assert j["ok"] is False and j["error"] and "\n" not in j["error"], j
    return j["error"]


@pytest.fixture
def server(tmp_path):
    """A wizard server over an unstarted synthetic session (no camera threads: the door only)."""
    session = synthetic_session(tmp_path / "out", size=SIZE, fps=5, seed=0)
    kw = {"timeout_s": 1.5} if "timeout_s" in WizardServer.__init__.__code__.co_varnames else {}
    srv = WizardServer(session, "127.0.0.1", 0, **kw).start()
    yield srv
    srv.stop()
    session.close()


# =============================================================================================
# Host, Origin, token, content type
# =============================================================================================
def test_it_binds_the_loopback_address_only(server):
    assert server.socket.getsockname()[0] == "127.0.0.1"
    assert server.url.startswith("http://127.0.0.1:")


@pytest.mark.parametrize("host", ["evil.example", "evil.example:{port}", "127.0.0.1.evil.example:{port}",
                                  "localhost.evil.example:{port}", "127.0.0.1:1", "192.168.1.7:{port}", ""])
def test_a_foreign_host_is_refused(server, host):
    """DNS rebinding: a page on evil.example resolving to 127.0.0.1 sends its own name as Host."""
    host = host.format(port=server.server_address[1])
    status, _, body = _get(server, "/api/state", host=host)
    assert status in (400, 403) and "host" in _one_line_error(body).lower()
    status, _, body = _post(server, "/api/auto", {"on": True}, host=host)
    assert status in (400, 403)
    assert server.session.auto is False


@pytest.mark.parametrize("host", ["127.0.0.1:{port}", "localhost:{port}", "[::1]:{port}", "LOCALHOST:{port}"])
def test_the_loopback_hosts_are_served(server, host):
    status, _, body = _get(server, "/api/state", host=host.format(port=server.server_address[1]))
    assert status == 200 and json.loads(body)["mode"] == "single"


@pytest.mark.parametrize("headers", [{"Origin": "http://evil.example"}, {"Origin": "null"},
                                     {"Origin": "http://127.0.0.1:1"}, {"Sec-Fetch-Site": "cross-site"}])
def test_a_foreign_origin_is_refused(server, headers):
    status, _, body = _post(server, "/api/auto", {"on": True}, headers=headers)
    assert status == 403 and "origin" in _one_line_error(body).lower()
    assert server.session.auto is False
    status, _, _ = _get(server, "/api/state", headers=headers)
    assert status == 403


def test_the_page_own_origin_may_post(server):
    port = server.server_address[1]
    status, _, body = _post(server, "/api/auto", {"on": True},
                            headers={"Origin": f"http://127.0.0.1:{port}", "Sec-Fetch-Site": "same-origin"})
    assert status == 200 and json.loads(body)["ok"] and server.session.auto is True


@pytest.mark.parametrize("token", ["", "wrong", "A" * 43])
@pytest.mark.parametrize("path", ["/api/auto", "/api/capture", "/api/delete", "/api/calibrate", "/api/save",
                                  "/api/camera", "/api/rig"])
def test_every_action_needs_the_token(server, path, token):
    headers = {} if not token else {"X-Panocal-Token": token}
    status, _, body = _request(server, "POST", path, body=b'{"on": true, "name": "cam"}',
                               headers={"Content-Type": "application/json", **headers})
    assert status == 403 and "token" in _one_line_error(body)
    assert server.session.auto is False and server.session.message.startswith("press start")


@pytest.mark.parametrize("method", ["PUT", "DELETE", "PATCH"])
def test_other_methods_change_nothing(server, method):
    status, _, _ = _request(server, method, "/api/auto", body=b'{"on": true}',
                            headers={"Content-Type": "application/json"})
    assert status in (403, 405) and server.session.auto is False


def test_a_text_plain_post_is_refused_even_with_the_token(server):
    """A form or a no-preflight fetch from any page sends text/plain (or form) bodies."""
    for ctype in ("text/plain", "application/x-www-form-urlencoded", "multipart/form-data; boundary=x", ""):
        status, _, body = _post(server, "/api/auto", {"on": True}, ctype=ctype)
        assert status in (400, 415), (ctype, status)
        assert "json" in _one_line_error(body).lower()
    assert server.session.auto is False
    status, _, _ = _post(server, "/api/auto", {"on": True}, ctype="application/json; charset=utf-8")
    assert status == 200 and server.session.auto is True


def test_the_data_needs_the_token_and_the_page_says_where_to_find_it(server):
    for path in ("/api/state", "/api/live.jpg", "/api/coverage.png", "/report/cam/index.html"):
        status, _, _ = _request(server, "GET", path)
        assert status == 403, path
    status, _, body = _request(server, "GET", "/")
    assert status == 403 and b"printed in the terminal" in body and _token(server).encode() not in body
    assert _request(server, "GET", "/?token=wrong")[0] == 403
    status, headers, body = _request(server, "GET", f"/?token={_token(server)}")
    assert status == 200 and b'id="live"' in body and _token(server).encode() in body
    # the page's own requests carry it as a cookie (images, the report), for this port only
    cookie = headers["Set-Cookie"]
    assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and str(server.server_address[1]) in cookie
    jar = cookie.split(";")[0]
    status, _, body = _request(server, "GET", "/api/state", headers={"Cookie": jar})
    assert status == 200
    # a cookie is not enough to change anything: a POST needs the header
    status, _, _ = _request(server, "POST", "/api/auto", body=b'{"on": true}',
                            headers={"Cookie": jar, "Content-Type": "application/json"})
    assert status == 403 and server.session.auto is False
    assert server.page_url == server.url + "?token=" + _token(server)
    assert len(_token(server)) >= 32


# =============================================================================================
# malformed requests and resources
# =============================================================================================
def _raw(server, data: bytes, timeout=5.0) -> bytes:
    """Send raw bytes, return all the server answers until it closes (or ``timeout``)."""
    s = socket.create_connection(("127.0.0.1", server.server_address[1]), timeout=timeout)
    try:
        s.sendall(data)
        out = b""
        while True:
            chunk = s.recv(65536)
            if not chunk:
                return out
            out += chunk
            if b"\r\n\r\n" in out:
                head, _, rest = out.partition(b"\r\n\r\n")
                n = [int(h.split(b":")[1]) for h in head.split(b"\r\n") if h.lower().startswith(b"content-length:")]
                if n and len(rest) >= n[0]:
                    return out
    finally:
        s.close()


def _post_head(server, length: str, ctype="application/json") -> bytes:
    return (f"POST /api/auto HTTP/1.1\r\nHost: 127.0.0.1:{server.server_address[1]}\r\n"
            f"Content-Type: {ctype}\r\nX-Panocal-Token: {_token(server)}\r\nContent-Length: {length}\r\n\r\n").encode()


@pytest.mark.parametrize("length", ["-1", "+5", "1e3", "abc", "12 34", "99999999999999999999"])
def test_a_bad_or_huge_content_length_is_answered_at_once(server, length):
    t0 = time.monotonic()
    try:
        out = _raw(server, _post_head(server, length), timeout=5.0)
    except socket.timeout:
        pytest.fail(f"Content-Length: {length} parked the connection")
    assert time.monotonic() - t0 < 3.0
    status = int(out.split(b" ", 2)[1])
    assert status in (400, 413), out[:200]
    _one_line_error(out.partition(b"\r\n\r\n")[2])
    assert server.session.auto is False


def test_a_body_shorter_than_its_length_times_out(server):
    t0 = time.monotonic()
    try:
        out = _raw(server, _post_head(server, "100") + b'{"on"', timeout=8.0)
    except socket.timeout:
        pytest.fail("a short body parked the connection")
    assert time.monotonic() - t0 < 6.0
    assert out == b"" or int(out.split(b" ", 2)[1]) in (400, 408)
    assert server.session.auto is False


@pytest.mark.parametrize("depth", [30_000, 100_000])
def test_deeply_nested_json_is_a_400_with_a_message(server, depth, capfd):
    body = b'{"on": ' + b"[" * depth + b"]" * depth + b"}"
    status, _, reply = _request(server, "POST", "/api/auto", body=body,
                                headers={"Content-Type": "application/json", "X-Panocal-Token": _token(server)})
    assert status in (400, 413)
    msg = _one_line_error(reply)
    assert ("nested" in msg) if depth == 30_000 else ("large" in msg or "nested" in msg)
    time.sleep(0.2)
    err = capfd.readouterr().err
    assert "Traceback" not in err and "RecursionError" not in err
    assert server.session.auto is False
    assert _get(server, "/api/state")[0] == 200   # and the server goes on


def test_an_idle_connection_is_closed(server):
    s = socket.create_connection(("127.0.0.1", server.server_address[1]), timeout=10)
    try:
        t0 = time.monotonic()
        try:
            assert s.recv(100) == b""
        except socket.timeout:
            pytest.fail("an idle connection was kept open for 10 s")
        assert time.monotonic() - t0 < 6.0
    finally:
        s.close()


def test_many_idle_connections_are_bounded_and_a_normal_request_still_works(server):
    before = threading.active_count()
    idle = []
    try:
        for _ in range(300):
            idle.append(socket.create_connection(("127.0.0.1", server.server_address[1]), timeout=5))
        time.sleep(0.5)
        peak = threading.active_count() - before
        assert peak <= server.max_connections + 2, f"{peak} threads for 300 idle connections"
        t0 = time.monotonic()
        status, _, body = _get(server, "/api/state", timeout=5)
        assert status == 200 and json.loads(body)["mode"] == "single"
        assert time.monotonic() - t0 < 2.0
    finally:
        for s in idle:
            s.close()


def test_a_huge_header_is_refused(server):
    out = _raw(server, b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1:%d\r\nX-A: %s\r\n\r\n"
               % (server.server_address[1], b"a" * 100_000))
    assert int(out.split(b" ", 2)[1]) in (400, 431)


# =============================================================================================
# the camera name and the CLI
# =============================================================================================
@pytest.mark.parametrize("name", ["../../x", "/abs/x", "..", "a/b", ".hidden"])
def test_a_camera_name_cannot_leave_the_output_folder(tmp_path, name):
    out = tmp_path / "deep" / "out"
    before = set(tmp_path.rglob("*"))
    with pytest.raises(Exception) as e:
        session = synthetic_session(out, size=SIZE, fps=20, seed=0, camera_name=name)
        try:
            session.start()
            time.sleep(1.0)
            session.set_auto(True)
            time.sleep(3.0)   # the synthetic person holds the board still: views/<name>/... are written
        finally:
            session.close()
    assert "camera name" in str(e.value) and type(e.value).__name__ == "UnsafeNameError"
    leaked = [p for p in set(tmp_path.rglob("*")) - before if out not in p.parents and p != out]
    assert leaked == []


def test_a_driver_or_layout_camera_name_is_checked_too(tmp_path):
    from panocal.calibration.boards import Checkerboard
    from panocal.io.names import UnsafeNameError
    from panocal.wizard.session import WizardSession

    for name in ("../x", "..", "/etc/x", 7):
        with pytest.raises(UnsafeNameError, match="camera name"):
            WizardSession({"a": object(), name: object()}, Checkerboard(7, 5, 0.05), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _console_script() -> str:
    return str(Path(sys.executable).parent / "panocal")


def test_cli_refuses_a_traversing_camera_name(tmp_path):
    r = subprocess.run([_console_script(), "wizard", "--port", "0", "--camera-name", "../../x", "-o", "w"],
                       capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert r.returncode == 1, r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("panocal:") and "internal error" not in err[0], r.stderr
    assert "--camera-name" in err[0] and "../../x" in err[0]
    assert not (tmp_path / "w").exists() and list(tmp_path.iterdir()) == []


def test_cli_prints_a_loopback_url_with_a_token_and_serves_it(tmp_path):
    proc = subprocess.Popen([_console_script(), "wizard", "--driver", "synthetic", "--port", "0", "--size", "160",
                             "-o", "w"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
                            env={**os.environ, "COLUMNS": "300"})
    try:
        line = proc.stdout.readline()
        assert "panocal wizard: open http://127.0.0.1:" in line, line + proc.stderr.read()
        url = line.split("open ")[1].split()[0]
        u = urlsplit(url)
        token = parse_qs(u.query)["token"][0]
        assert u.hostname == "127.0.0.1" and len(token) >= 32
        conn = http.client.HTTPConnection(u.hostname, u.port, timeout=10)
        conn.request("GET", f"/?{u.query}")
        r = conn.getresponse()
        page = r.read()
        assert r.status == 200 and b'id="live"' in page and token.encode() in page
        conn.request("POST", "/api/auto", body=b'{"on": true}', headers={"Content-Type": "application/json"})
        r = conn.getresponse()
        assert r.status == 403 and b"token" in r.read()
        conn.request("POST", "/api/auto", body=b'{"on": true}',
                     headers={"Content-Type": "application/json", "X-Panocal-Token": token})
        r = conn.getresponse()
        assert r.status == 200 and json.loads(r.read())["ok"]
        conn.request("GET", "/api/state", headers={"X-Panocal-Token": token})
        r = conn.getresponse()
        assert r.status == 200 and json.loads(r.read())["auto"] is True
        conn.close()
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
