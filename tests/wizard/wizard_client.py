"""A client of a running wizard's HTTP API for the tests (test_wizard.py, test_wizard_rig.py), and
the server a test starts: the page URL carries the per-run token, every request sends it."""

import json
import time
import urllib.error
import urllib.parse
import urllib.request
from contextlib import contextmanager

from panocal.wizard.server import WizardServer


def split(url):
    """The base URL and the token of a wizard's page URL (``http://127.0.0.1:PORT/?token=...``)."""
    u = urllib.parse.urlsplit(url)
    return f"{u.scheme}://{u.netloc}/", urllib.parse.parse_qs(u.query).get("token", [""])[0]


def get(url, path):
    """(status, content type, body) of GET ``path`` (the page itself with the token in its query)."""
    base, token = split(url)
    query = f"?token={token}" if path.lstrip("/") == "" else ""
    req = urllib.request.Request(base + path.lstrip("/") + query, headers={"X-Panocal-Token": token})
    with urllib.request.urlopen(req, timeout=10) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


def state(url):
    return json.loads(get(url, "api/state")[2])


def post(url, path, body=None, raw=None):
    """(status, JSON answer) of POST ``path`` with the JSON ``body`` (or the bytes ``raw``)."""
    data = raw if raw is not None else json.dumps(body or {}).encode()
    base, token = split(url)
    req = urllib.request.Request(base + path.lstrip("/"), data=data, method="POST",
                                 headers={"Content-Type": "application/json", "X-Panocal-Token": token})
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def wait(url, pred, timeout_s, what):
    """The first state for which ``pred(state)`` holds, polled every 0.2 s; AssertionError naming
    ``what`` and the last state after ``timeout_s``."""
    t_end = time.monotonic() + timeout_s
    s = None
    while time.monotonic() < t_end:
        s = state(url)
        if pred(s):
            return s
        time.sleep(0.2)
    raise AssertionError(f"timed out waiting for {what}; last state: {json.dumps(s)[:1500]}")


@contextmanager
def serving(session):
    """``session`` started and served on 127.0.0.1 (a free port): yields the server; both stop after."""
    server = WizardServer(session, "127.0.0.1", 0)
    session.start()
    server.start()
    try:
        yield server
    finally:
        server.stop()
        session.close()
