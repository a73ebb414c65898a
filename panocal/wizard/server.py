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
    ``POST /api/delete``                   delete the last kept view
    ``POST /api/calibrate``                calibrate the active camera (runs in the background)
    ``POST /api/save``                     save its calibration (rigs: next camera, rig steps)
    ``POST /api/camera`` ``{"name": "b"}`` make another camera of the rig the active one
    ``POST /api/rig``                      run the rig calibration and check now

Actions answer ``{"ok": true, "message": ...}``, or ``{"ok": false, "error": "<one line>"}`` with
status 409 when the action cannot be done now (400 for a bad request). Request bodies are parsed
with :func:`json.loads` only; nothing is ever evaluated or unpickled.
"""

from __future__ import annotations

import json
import math
import mimetypes
import re
import threading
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

    @property
    def session(self) -> WizardSession:
        return self.server.session  # type: ignore[attr-defined]

    def log_message(self, fmt, *args) -> None:  # quiet: the page polls several times a second
        if self.server.verbose:  # type: ignore[attr-defined]
            super().log_message(fmt, *args)

    # ---- replies --------------------------------------------------------------------------------
    def _send(self, status: int, body: bytes, ctype: str, *, cache: bool = False) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "max-age=60" if cache else "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, status: int, obj) -> None:
        self._send(status, json.dumps(_clean(obj), allow_nan=False).encode(), "application/json")

    def _error(self, status: int, msg: str) -> None:
        self._json(status, {"ok": False, "error": " ".join(str(msg).split())})

    def _no_content(self) -> None:
        self.send_response(HTTPStatus.NO_CONTENT)
        self.send_header("Content-Length", "0")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()

    # ---- GET ----------------------------------------------------------------------------------
    def do_HEAD(self) -> None:
        self.do_GET()

    def do_GET(self) -> None:
        url = urlsplit(self.path)
        path = unquote(url.path)
        query = parse_qs(url.query)
        camera = (query.get("camera") or [None])[0]
        try:
            if path in ("/", "/index.html"):
                return self._static("index.html")
            if path.startswith("/static/"):
                return self._static(path[len("/static/"):])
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
            return self._error(404, f"no such page: {path}")
        except WizardError as exc:
            return self._error(409, str(exc))
        except (BrokenPipeError, ConnectionResetError):
            return None
        except Exception as exc:  # a bug: one line for the page, not a dropped connection
            return self._error(500, f"internal error: {type(exc).__name__}: {exc}")

    def _static(self, name: str) -> None:
        if name not in _STATIC_FILES:
            return self._error(404, f"no such file: {name}")
        self._send(200, (STATIC / name).read_bytes(), _STATIC_FILES[name])

    # ---- POST ---------------------------------------------------------------------------------
    def _body(self) -> dict:
        n = int(self.headers.get("Content-Length") or 0)
        if n > _MAX_BODY:
            raise ValueError(f"request body too large ({n} bytes)")
        raw = self.rfile.read(n) if n else b""
        if not raw.strip():
            return {}
        obj = json.loads(raw.decode("utf-8"))
        if not isinstance(obj, dict):
            raise ValueError("the request body must be a JSON object")
        return obj

    def do_POST(self) -> None:
        path = urlsplit(self.path).path
        s = self.session
        actions = {
            "/api/auto": lambda b: s.set_auto(bool(b.get("on", True))),
            "/api/capture": lambda b: s.capture_now(),
            "/api/delete": lambda b: s.delete_last(),
            "/api/calibrate": lambda b: s.calibrate(),
            "/api/save": lambda b: s.save(),
            "/api/camera": lambda b: s.select_camera(str(b.get("name", ""))),
            "/api/rig": lambda b: s.calibrate_rig(),
        }
        try:
            body = self._body()
        except (ValueError, UnicodeDecodeError) as exc:
            return self._error(400, f"bad request: {exc}")
        if path not in actions:
            return self._error(404, f"no such action: {path}")
        try:
            msg = actions[path](body)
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


class WizardServer(ThreadingHTTPServer):
    """The HTTP server of a :class:`WizardSession`; :meth:`start` serves from a background thread.

    Attributes
    ----------
    session : the wizard session.
    url : ``http://HOST:PORT/`` (with the port actually bound, also for port 0).
    """

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, session: WizardSession, host: str = "127.0.0.1", port: int = 0, *, verbose: bool = False):
        super().__init__((host, int(port)), _Handler)
        self.session = session
        self.verbose = verbose
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.server_address[:2]
        if ":" in str(host):
            host = f"[{host}]"
        return f"http://{host}:{port}/"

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
