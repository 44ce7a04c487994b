"""``histscene review SCENE --serve``: the review page on 127.0.0.1 with one POST endpoint that saves decisions.

GET ``/`` serves a freshly generated page (so a reload shows the saved decisions), GET ``/overlays/<file>.png``
the overlays; POST ``/api/decisions`` with ``{"decisions": {id: "accept"|"reject"}}`` records them as a
person's decisions and writes the decisions file atomically. Errors answer 400 (bad request or unknown ids) or
409 (the file on disk is invalid and is kept as it is) with ``{"error": message}``.
"""

from __future__ import annotations

import json
import logging
import threading
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

from histscene.errors import HistsceneError
from histscene.layout import SceneLayout
from histscene.review import decisions as dec
from histscene.review.page import page_data, render_page

log = logging.getLogger(__name__)

MAX_BODY = 1 << 20  # bytes: a decisions POST is a few kB; refuse anything absurd


def make_server(layout: SceneLayout, port: int = 8765) -> ThreadingHTTPServer:
    """A server bound to 127.0.0.1:``port`` (0: any free port); call ``serve_forever`` on it."""
    lock = threading.Lock()

    class Handler(BaseHTTPRequestHandler):
        def log_message(self, fmt, *args):
            log.debug("review server: " + fmt, *args)

        def _send(self, status: int, body: bytes, ctype: str) -> None:
            self.send_response(status)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def _json(self, status: int, data: dict) -> None:
            self._send(status, json.dumps(data).encode(), "application/json")

        def do_GET(self):  # noqa: N802 (http.server's naming)
            path = self.path.split("?", 1)[0]
            if path in ("/", "/review.html"):
                try:
                    html = render_page(page_data(layout))
                except (FileNotFoundError, ValueError) as err:
                    self._send(HTTPStatus.INTERNAL_SERVER_ERROR, str(err).encode(), "text/plain; charset=utf-8")
                    return
                self._send(HTTPStatus.OK, html.encode(), "text/html; charset=utf-8")
                return
            if path.startswith("/overlays/"):
                name = path[len("/overlays/") :]
                target = layout.overlays_dir / name
                # only plain file names inside the overlays folder: no traversal
                if "/" in name or "\\" in name or name.startswith(".") or not target.is_file():
                    self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")
                    return
                self._send(HTTPStatus.OK, target.read_bytes(), "image/png")
                return
            self._send(HTTPStatus.NOT_FOUND, b"not found", "text/plain")

        def do_POST(self):  # noqa: N802
            if self.path.split("?", 1)[0] != "/api/decisions":
                self._json(HTTPStatus.NOT_FOUND, {"error": "unknown endpoint"})
                return
            length = int(self.headers.get("Content-Length") or 0)
            if length <= 0 or length > MAX_BODY:
                self._json(HTTPStatus.BAD_REQUEST, {"error": f"body must be 1..{MAX_BODY} bytes"})
                return
            try:
                body = json.loads(self.rfile.read(length))
                updates = body["decisions"]
                if not isinstance(updates, dict) or not all(v in dec.DECISIONS for v in updates.values()):
                    raise HistsceneError("'decisions' must map image ids to 'accept' or 'reject'")
            except (ValueError, KeyError, TypeError) as err:
                self._json(HTTPStatus.BAD_REQUEST, {"error": f"bad request: {err}"})
                return
            with lock:
                try:
                    doc = dec.load(layout)
                except ValueError as err:
                    self._json(HTTPStatus.CONFLICT, {"error": f"{err}; fix or remove it, nothing was saved"})
                    return
                try:
                    dec.check_ids(updates, dec.registered_ids(layout), "POST /api/decisions")
                except (ValueError, FileNotFoundError) as err:
                    self._json(HTTPStatus.BAD_REQUEST, {"error": str(err)})
                    return
                doc = dec.apply_person(doc, updates)
                dec.save(layout, doc)
            self._json(HTTPStatus.OK, {"ok": True, "decisions": doc})

    return ThreadingHTTPServer(("127.0.0.1", port), Handler)


def serve(layout: SceneLayout, port: int = 8765) -> int:
    """Serve the review page until interrupted."""
    server = make_server(layout, port)
    print(f"review page for {layout.name}: http://127.0.0.1:{server.server_address[1]}/  (Ctrl-C to stop)")
    try:
        server.serve_forever()
    finally:
        server.server_close()
    return 0
