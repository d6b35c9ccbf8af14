"""`snnsweep serve`: the rendered dashboards folder over HTTP on loopback, for people who prefer a URL."""
from __future__ import annotations

import functools
import http.server
from pathlib import Path

from snnsweep.errors import UserError


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, fmt: str, *args) -> None:  # one line per request is noise in a terminal
        pass


def make_server(out_dir: str | Path = "dashboards", host: str = "127.0.0.1", port: int = 8000) -> http.server.ThreadingHTTPServer:
    """A server for `out_dir` (port 0: any free port); call serve_forever() on it."""
    root = Path(out_dir)
    if not (root / "index.html").exists():
        raise UserError(f"no dashboards in {root} (render them first: snnsweep report <sweep>)")
    handler = functools.partial(_QuietHandler, directory=str(root.resolve()))
    try:
        return http.server.ThreadingHTTPServer((host, port), handler)
    except OSError as exc:
        raise UserError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None


def serve(out_dir: str | Path = "dashboards", host: str = "127.0.0.1", port: int = 8000) -> None:
    """Serve until Ctrl-C."""
    server = make_server(out_dir, host, port)
    h, p = server.server_address[:2]
    print(f"serving {Path(out_dir).resolve()} at http://{h}:{p}/  (Ctrl-C stops)")
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
