"""The wizard's web server: a JSON API and a small static page, on the standard library's
:class:`~http.server.ThreadingHTTPServer` (bound to 127.0.0.1 unless told otherwise).

Routes
    ``GET /``                              the page (``static/index.html``); ``/static/<file>`` its JS and CSS
    ``GET /api/state``                     :meth:`WizardSession.status` as JSON
    ``GET /api/live.jpg[?camera=NAME]``    the latest live view (JPEG, corners drawn); 204 before the first frame
    ``GET /api/coverage.png[?camera=NAME]`` the coverage plot (PNG); 204 before the first frame
    ``GET /report/<camera>/<file>``        a file of that camera's calibration report
    ``POST /api/auto`` ``{"on": true}``    start / stop auto-capture
    ``POST /api/capture``                  keep the current view now
    ``GET /rig/<file>``                    a file of the rig check's report (``rig.png``: the plot of the rig)
    ``POST /api/delete`` ``{"number": 3}``  delete kept view 3 of the active camera (no number: the last one)
    ``POST /api/controls`` ``{"camera": "a", "exposure_us": 5000, "gain": 400, "focus": 120}``
                                           set a camera's exposure / gain / focus (fields left out: unchanged)
    ``POST /api/calibrate``                calibrate the active camera (runs in the background)
    ``POST /api/save``                     save its calibration (rigs: next camera, rig steps)
    ``POST /api/camera`` ``{"name": "b"}`` make another camera of the rig the active one
    ``POST /api/rig``                      run the rig calibration and check now

Actions answer ``{"ok": true, "message": ...}``, or ``{"ok": false, "error": "<one line>"}`` with
status 409 when the action cannot be done now (400 for a bad request). Request bodies are parsed
with :func:`json.loads` only; nothing is ever evaluated or unpickled.

The door (any web page the operator opens can send requests to 127.0.0.1, so every request is checked)
    * ``Host`` must be ``127.0.0.1:PORT``, ``localhost:PORT`` or ``[::1]:PORT`` (or the address given
      with ``--host``): a DNS-rebinding page sends its own name and gets a 403.
    * A request with an ``Origin`` must come from one of those origins, and one with
      ``Sec-Fetch-Site`` from the same origin (or a typed URL): other pages get a 403.
    * Every run has a secret token (:attr:`WizardServer.token`, :func:`secrets.token_urlsafe`); the
      URL printed at start carries it (``/?token=...``). ``GET /`` with it serves the page with the
      token in a ``<meta>`` tag and sets an ``HttpOnly; SameSite=Strict`` cookie for this port (for
      the page's images and the report); without it, a page saying to open the printed URL. Every
      ``/api`` and ``/report`` request needs the token (header ``X-Panocal-Token``, the cookie or
      ``?token=``); every POST needs the header itself, and ``Content-Type: application/json``
      (a form or ``text/plain`` POST, which needs no CORS preflight, gets a 415). Tokens are
      compared with :func:`hmac.compare_digest`. Other methods get a 405.
    * Bodies: ``Content-Length`` of digits only (else 400), at most 64 KiB (else 413), read within the
      connection timeout (else 408); JSON nested too deeply is a 400 with its message.
    * Connections: each has a socket timeout (``timeout_s``, idle keep-alive connections are closed);
      at most ``max_connections`` at once (so as many threads): when full, the connection idle the
      longest is closed for the new one, or the new one gets a 503 when none is idle.

Why the standard library and not Starlette/uvicorn: the wizard needs a handful of JSON routes and
two images; the checks above are a few dozen lines here, keep the package free of an ASGI stack and
keep every existing wizard test (including the Playwright one) as it was.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import math
import mimetypes
import re
import secrets
import socket
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, unquote, urlsplit

from panocal.wizard.session import WizardError, WizardSession

__all__ = ["STATIC", "WizardServer", "make_server"]

#: The page's files.
STATIC = Path(__file__).resolve().parent / "static"
_STATIC_FILES = {"index.html": "text/html; charset=utf-8", "wizard.js": "text/javascript; charset=utf-8",
                 "wizard.css": "text/css; charset=utf-8"}
_REPORT_FILE = re.compile(r"^[A-Za-z0-9_.-]+\.(png|html|json)$")
_MAX_BODY = 64 * 1024
_DIGITS = re.compile(r"^[0-9]{1,12}$")
#: the header the page's JS sends the token in
TOKEN_HEADER = "X-Panocal-Token"
#: where the page's token goes (index.html holds it empty)
_TOKEN_META = '<meta name="panocal-token" content="">'
_NO_TOKEN_PAGE = """<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>panocal calibration wizard</title></head>
<body><h1>panocal calibration wizard</h1>
<p>This page needs this run's token: open the URL printed in the terminal where
<code>panocal wizard</code> runs (it ends in <code>/?token=...</code>).</p></body></html>
"""


class _Refused(Exception):
    """A request refused before it reached the session: status and one line."""

    def __init__(self, status: int, msg: str):
        super().__init__(msg)
        self.status = status


def _clean(obj):
    """``obj`` with numpy scalars and arrays made plain, and NaN / inf made None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _clean(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return obj


class _Handler(BaseHTTPRequestHandler):
    server_version = "panocal-wizard"
    protocol_version = "HTTP/1.1"
    server: "WizardServer"

    @property
    def session(self) -> WizardSession:
        return self.server.session

    def setup(self) -> None:
        self.timeout = self.server.timeout_s  # socket timeout of this connection (StreamRequestHandler)
        super().setup()

    def log_message(self, fmt, *args) -> None:  # quiet: the page polls several times a second
        if self.server.verbose:
            super().log_message(fmt, *args)

    def handle_one_request(self) -> None:
        self.server._mark(self.connection, busy=False)   # waiting for a request: may be closed for another
        try:
            super().handle_one_request()
        except (ConnectionError, TimeoutError, OSError):
            self.close_connection = True

    def parse_request(self) -> bool:
        ok = super().parse_request()
        if ok:
            self.server._mark(self.connection, busy=True)
        return ok

    # ---- replies --------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False,
              headers: dict[str, str] | None = None) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.send_header("X-Frame-Options", "DENY")
        self.send_header("Referrer-Policy", "no-referrer")
        for k, v in (headers or {}).items():
            self.send_header(k, v)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj, **kw) -> None:
        self._send(status, json.dumps(_clean(obj), allow_nan=False).encode(), "application/json", **kw)

    def _error(self, status: int, msg: str, **kw) -> None:
        self._json(status, {"ok": False, "error": " ".join(str(msg).split())}, **kw)

    def _refuse(self, exc: _Refused) -> None:
        self.close_connection = True   # a body may be left unread: never read it as the next request
        headers = {"Allow": "GET, HEAD, POST"} if exc.status == 405 else None
        self._error(exc.status, str(exc), headers=headers)

    def _no_content(self) -> None:
        self.send_response(HTTPStatus.NO_CONTENT)
        self.send_header("Content-Length", "0")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()

    # ---- the door -------------------------------------------------------------------------------
    def _check_sender(self) -> None:
        """Refuse a foreign Host (DNS rebinding), Origin or fetch site (another page)."""
        srv = self.server
        host = self.headers.get("Host")
        if not srv.host_allowed(host):
            raise _Refused(403, f"foreign Host header {host!r} refused: open the wizard at {srv.url}")
        origin = self.headers.get("Origin")
        if origin is not None and origin.strip().lower() not in srv.origins:
            raise _Refused(403, f"requests from other pages are refused (Origin {origin!r}, "
                                f"not the wizard's own origin {srv.url.rstrip('/')})")
        site = self.headers.get("Sec-Fetch-Site")
        if site is not None and site.strip().lower() not in ("same-origin", "none"):
            raise _Refused(403, f"requests from other pages are refused (Sec-Fetch-Site: {site}, "
                                f"not the wizard's own origin {srv.url.rstrip('/')})")

    def _given_tokens(self, query: dict) -> list[str]:
        """The tokens this request shows: header, cookie of this port, ``?token=``."""
        out = [v for v in (self.headers.get_all(TOKEN_HEADER) or [])]
        name = self.server.cookie_name
        for header in self.headers.get_all("Cookie") or []:
            for part in header.split(";"):
                k, sep, v = part.strip().partition("=")
                if sep and k == name:
                    out.append(v.strip())
        out += query.get("token", [])
        return out

    def _check_token(self, given: list[str]) -> None:
        if not given:
            raise _Refused(403, "missing token: open the URL printed in the terminal (it carries this run's token)")
        if not any(self.server.token_ok(t) for t in given):
            raise _Refused(403, "wrong token: open the URL printed in the terminal (this run's token)")

    # ---- GET ----------------------------------------------------------------------------------
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        path = unquote(url.path)
        query = parse_qs(url.query)
        camera = (query.get("camera") or [None])[0]
        try:
            self._check_sender()
            if path in ("/", "/index.html"):
                return self._page(self._given_tokens(query))
            if path.startswith("/static/"):
                return self._static(path[len("/static/"):])
            self._check_token(self._given_tokens(query))
            if path == "/api/state":
                return self._json(200, self.session.status())
            if path == "/api/live.jpg":
                if camera is not None and camera not in self.session.cameras:
                    return self._error(404, f"no camera {camera!r}")
                data = self.session.live_jpeg(camera)
                return self._no_content() if data is None else self._send(200, data, "image/jpeg")
            if path == "/api/coverage.png":
                data = self.session.coverage_png(camera)
                return self._no_content() if data is None else self._send(200, data, "image/png")
            if path.startswith("/report/"):
                parts = path[len("/report/"):].split("/")
                if len(parts) == 2 and _REPORT_FILE.match(parts[1]):
                    p = self.session.report_file(parts[0], parts[1])
                    if p is not None:
                        ctype = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
                        return self._send(200, p.read_bytes(), ctype)
                return self._error(404, f"no report file {path}")
            if path.startswith("/rig/"):
                name = path[len("/rig/"):]
                p = self.session.rig_file(name) if _REPORT_FILE.match(name) else None
                if p is not None:
                    ctype = mimetypes.guess_type(p.name)[0] or "application/octet-stream"
                    return self._send(200, p.read_bytes(), ctype)
                return self._error(404, f"no rig report file {path}")
            return self._error(404, f"no such page: {path}")
        except _Refused as exc:
            return self._refuse(exc)
        except WizardError as exc:
            return self._error(409, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            return None
        except Exception as exc:  # a bug: one line for the page, not a dropped connection
            return self._error(500, f"internal error: {type(exc).__name__}: {exc}")

    def _page(self, given: list[str]) -> None:
        """The page with this run's token, and its cookie; without the token, where to find it."""
        if not any(self.server.token_ok(t) for t in given):
            return self._send(403, _NO_TOKEN_PAGE.encode(), "text/html; charset=utf-8")
        tok = self.server.token
        html = (STATIC / "index.html").read_text(encoding="utf-8")
        html = html.replace(_TOKEN_META, f'<meta name="panocal-token" content="{tok}">')
        cookie = f"{self.server.cookie_name}={tok}; Path=/; HttpOnly; SameSite=Strict"
        self._send(200, html.encode(), "text/html; charset=utf-8",
                   headers={"Set-Cookie": cookie, "Content-Security-Policy": "frame-ancestors 'none'"})

    def _static(self, name: str) -> None:
        if name not in _STATIC_FILES:
            return self._error(404, f"no such file: {name}")
        self._send(200, (STATIC / name).read_bytes(), _STATIC_FILES[name])

    # ---- POST ---------------------------------------------------------------------------------
    def _body(self) -> dict:
        """The request's JSON object (``{}`` for an empty body); :class:`_Refused` for anything else."""
        if self.headers.get("Transfer-Encoding") is not None:
            raise _Refused(411, "give the body with a Content-Length (no Transfer-Encoding)")
        ctype = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if ctype != "application/json":
            raise _Refused(415, f"the request body must be JSON (Content-Type: application/json, "
                                f"not {ctype or 'none'!r})")
        lengths = self.headers.get_all("Content-Length") or []
        if len(lengths) > 1:
            raise _Refused(400, "more than one Content-Length header")
        text = lengths[0].strip() if lengths else "0"
        if not _DIGITS.match(text):
            raise _Refused(400, f"bad Content-Length {text[:40]!r} (a number of bytes)")
        n = int(text)
        if n > _MAX_BODY:
            raise _Refused(413, f"request body too large ({n} bytes, at most {_MAX_BODY})")
        raw = self._read(n)
        if not raw.strip():
            return {}
        try:
            obj = json.loads(raw.decode("utf-8"))
        except RecursionError:
            raise _Refused(400, "bad request: the JSON body is nested too deeply") from None
        except (ValueError, UnicodeDecodeError) as exc:
            raise _Refused(400, f"bad request: the body is not JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise _Refused(400, "bad request: the request body must be a JSON object")
        return obj

    def _read(self, n: int) -> bytes:
        """``n`` bytes of body, all within the connection timeout (a 408 otherwise)."""
        deadline = time.monotonic() + self.server.timeout_s
        buf = bytearray()
        try:
            while len(buf) < n:
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError
                self.connection.settimeout(left)
                chunk = self.rfile.read1(n - len(buf))
                if not chunk:
                    raise _Refused(400, f"the body ended after {len(buf)} of {n} bytes")
                buf += chunk
        except TimeoutError:
            raise _Refused(408, f"the body did not arrive in {self.server.timeout_s:g} s "
                                f"({len(buf)} of {n} bytes)") from None
        finally:
            self.connection.settimeout(self.server.timeout_s)
        return bytes(buf)

    def do_POST(self) -> None:
        path = urlsplit(self.path).path
        s = self.session
        actions = {
            "/api/auto": lambda b: s.set_auto(_field(b, "on", bool, True)),
            "/api/capture": lambda b: s.capture_now(),
            "/api/delete": lambda b: s.delete_view(_field(b, "number", int, None, optional=True)),
            "/api/controls": lambda b: s.set_controls(_field(b, "camera", str, None, optional=True),
                                                      **{k: _field(b, k, (int, float), None, optional=True)
                                                         for k in ("exposure_us", "gain", "focus")}),
            "/api/calibrate": lambda b: s.calibrate(),
            "/api/save": lambda b: s.save(),
            "/api/camera": lambda b: s.select_camera(_field(b, "name", str, "")),
            "/api/rig": lambda b: s.calibrate_rig(),
        }
        try:
            self._check_sender()
            self._check_token(self.headers.get_all(TOKEN_HEADER) or [])   # the header: never a cookie alone
            body = self._body()
            if path not in actions:
                return self._error(404, f"no such action: {path}")
            msg = actions[path](body)
        except _Refused as exc:
            return self._refuse(exc)
        except WizardError as exc:
            s.show_error(str(exc))
            return self._error(409, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            return None
        except Exception as exc:
            msg = f"internal error: {type(exc).__name__}: {exc}"
            s.show_error(msg)
            return self._error(500, msg)
        self._json(200, {"ok": True, "message": msg})

    def _other_method(self) -> None:
        try:
            self._check_sender()
            raise _Refused(405, f"method {self.command} is not allowed (GET, HEAD or POST)")
        except _Refused as exc:
            self._refuse(exc)

    do_PUT = do_DELETE = do_PATCH = do_OPTIONS = _other_method


def _field(body: dict, key: str, kind, default, *, optional: bool = False):
    """``body[key]`` if it is a ``kind`` (``default`` if absent; with ``optional`` also if null), else a 400."""
    v = body.get(key, default)
    if optional and v is None:
        return None
    bad_bool = bool not in (kind if isinstance(kind, tuple) else (kind,)) and isinstance(v, bool)
    if not isinstance(v, kind) or bad_bool:
        what = {bool: "boolean", str: "string", int: "whole number"}.get(kind, "number")
        raise _Refused(400, f"bad request: {key!r} must be a {what}, not {v!r:.40}")
    return v


class WizardServer(ThreadingHTTPServer):
    """The HTTP server of a :class:`WizardSession`; :meth:`start` serves from a background thread.

    Parameters
    ----------
    session : the wizard session.
    host, port : the address to bind (default 127.0.0.1, this machine only; port 0: any free port).
    verbose : log every request to stderr.
    timeout_s : socket timeout of a connection, s (an idle keep-alive connection is closed after it;
        a request body must arrive within it).
    max_connections : connections (so handler threads) served at once.
    token : this run's secret (default: :func:`secrets.token_urlsafe` of 32 bytes).

    Attributes
    ----------
    url : ``http://HOST:PORT/`` (with the port actually bound, also for port 0).
    page_url : :attr:`url` with ``?token=``: the URL to open (and to print).
    token : the secret every API request must show.
    """

    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, session: WizardSession, host: str = "127.0.0.1", port: int = 0, *, verbose: bool = False,
                 timeout_s: float = 10.0, max_connections: int = 32, token: str | None = None):
        if ":" in str(host):
            self.address_family = socket.AF_INET6
        super().__init__((host, int(port)), _Handler)
        self.session = session
        self.verbose = verbose
        self.timeout_s = float(timeout_s)
        self.max_connections = int(max_connections)
        self.token = token or secrets.token_urlsafe(32)
        self._token_b = self.token.encode()
        self._conns: dict[socket.socket, list] = {}    # connection -> [busy, since (monotonic s)]
        self._conns_lock = threading.Lock()
        self._thread: threading.Thread | None = None
        port = self.server_address[1]
        self.cookie_name = f"panocal_wizard_{port}"
        names = {"127.0.0.1", "localhost", "[::1]"}
        self._any_ip = False
        try:
            ip = ipaddress.ip_address(str(host))
            if ip.is_unspecified:
                self._any_ip = True   # 0.0.0.0 / ::  -- any address of this machine, but never a DNS name
            else:
                names.add(f"[{ip.compressed}]" if ip.version == 6 else ip.compressed)
        except ValueError:
            names.add(str(host).lower())
        self.hosts = frozenset({f"{n}:{port}" for n in names} | (names if port == 80 else set()))
        self.origins = frozenset(f"http://{h}" for h in self.hosts)

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        if ":" in str(host):
            host = f"[{host}]"
        return f"http://{host}:{port}/"

    @property
    def page_url(self) -> str:
        return f"{self.url}?token={self.token}"

    def token_ok(self, given: str) -> bool:
        """``given`` is this run's token (constant-time comparison)."""
        try:
            return hmac.compare_digest(given.encode(), self._token_b)
        except (AttributeError, UnicodeEncodeError):
            return False

    def host_allowed(self, host: str | None) -> bool:
        """``host`` (a ``Host`` header) names this server: a loopback name or the bound address, with its
        port; never another DNS name (DNS rebinding)."""
        if not host:
            return False
        h = host.strip().lower()
        if h in self.hosts:
            return True
        if self._any_ip:   # bound to every address: any IP literal with our port
            name, sep, port = h.rpartition(":")
            try:
                ipaddress.ip_address(name.strip("[]"))
            except ValueError:
                return False
            return bool(sep) and port == str(self.server_address[1])
        return False

    # ---- connections ----------------------------------------------------------------------------
    def process_request(self, request, client_address) -> None:
        """Serve ``request`` in a thread if a slot is free (closing the connection idle the longest for
        it if need be), else answer 503 at once."""
        with self._conns_lock:
            if len(self._conns) >= self.max_connections:
                idle = [(since, id(c), c) for c, (busy, since) in self._conns.items() if not busy]
                if idle:
                    victim = min(idle)[2]
                    del self._conns[victim]
                    try:
                        victim.shutdown(socket.SHUT_RDWR)   # its thread's read returns: it ends
                    except OSError:
                        pass
            if len(self._conns) >= self.max_connections:
                self._busy_reply(request)
                return
            self._conns[request] = [False, time.monotonic()]
        try:
            super().process_request(request, client_address)
        except Exception:
            with self._conns_lock:
                self._conns.pop(request, None)
            self.shutdown_request(request)

    def _busy_reply(self, request) -> None:
        body = json.dumps({"ok": False, "error": "the wizard is busy: too many connections, try again"}).encode()
        head = (f"HTTP/1.1 503 Service Unavailable\r\nContent-Type: application/json\r\nContent-Length: {len(body)}"
                f"\r\nRetry-After: 1\r\nConnection: close\r\n\r\n").encode()
        try:
            request.settimeout(0.5)
            request.sendall(head + body)
        except OSError:
            pass
        self.shutdown_request(request)

    def _mark(self, conn, *, busy: bool) -> None:
        with self._conns_lock:
            st = self._conns.get(conn)
            if st is not None:
                st[0], st[1] = busy, time.monotonic()

    def shutdown_request(self, request) -> None:
        with self._conns_lock:
            self._conns.pop(request, None)
        super().shutdown_request(request)

    @property
    def n_connections(self) -> int:
        """Connections being served now."""
        with self._conns_lock:
            return len(self._conns)

    def handle_error(self, request, client_address) -> None:
        """One line on stderr for an unexpected error of a connection (never a traceback); nothing for a
        connection the client dropped or that timed out."""
        exc = sys.exc_info()[1]
        if isinstance(exc, (ConnectionError, TimeoutError)):
            return
        print(f"panocal wizard: error serving {client_address[0]}: {type(exc).__name__}: {exc}", file=sys.stderr)

    def start(self) -> "WizardServer":
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.2},
                                        name="wizard-http", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop serving (if :meth:`start` was called) and close the socket."""
        if self._thread is not None:
            self.shutdown()
        self.server_close()
        if self._thread is not None:
            self._thread.join(timeout=5)


def make_server(session: WizardSession, host: str = "127.0.0.1", port: int = 0, **kw) -> WizardServer:
    """A :class:`WizardServer` for ``session`` bound to ``host:port`` (port 0: any free port)."""
    return WizardServer(session, host, port, **kw)
