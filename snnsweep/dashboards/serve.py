"""`snnsweep serve`: the rendered dashboards folder over HTTP on loopback, for people who prefer a URL.

Only regular files whose resolved path lies inside the folder are served (a symlink out of it is a
404), and only to requests whose Host is the bound address or localhost: a page on another site
cannot reach the server through a name it re-points at 127.0.0.1 (DNS rebinding).
"""
from __future__ import annotations

import functools
import http.server
import ipaddress
from http import HTTPStatus
from pathlib import Path

from snnsweep.errors import UserError

LOCAL_NAMES = {"localhost"}


def _host_name(header: str | None) -> str | None:
    """The name of a Host header without its port ("[::1]:8000" -> "::1"); None when missing or malformed."""
    if not header:
        return None
    header = header.strip().lower()
    if header.startswith("["):
        end = header.find("]")
        return header[1:end] if end > 0 else None
    return header.rsplit(":", 1)[0] if header.count(":") == 1 else header


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
    except ValueError:
        return False
    return True


class _FolderHandler(http.server.SimpleHTTPRequestHandler):
    """SimpleHTTPRequestHandler kept inside its folder, with the Host check in front of every request."""

    allowed_hosts: frozenset[str] = frozenset()
    any_ip_host = False  # bound to a wildcard address: any IP literal is a Host that no DNS answer can fake

    def log_message(self, fmt: str, *args) -> None:  # one line per request is noise in a terminal
        pass

    def send_head(self):  # noqa: ANN201 (the base class's protocol: a file object or None)
        name = _host_name(self.headers.get("Host"))
        if name is None or not (name in self.allowed_hosts or (self.any_ip_host and _is_ip(name))):
            self.send_error(HTTPStatus.MISDIRECTED_REQUEST, "unknown Host (use the address the server printed)")
            return None
        target = self._inside(Path(self.translate_path(self.path)))
        if target is not None and target.is_dir():
            index = target / "index.html"
            # a folder is shown by its index.html, which must pass the same check, or listed (it is inside)
            if index.exists() and (self._inside(index) is None or not self._inside(index).is_file()):
                target = None
        elif target is not None and not target.is_file():  # a FIFO or a device would block or leak
            target = None
        if target is None:
            self.send_error(HTTPStatus.NOT_FOUND, "File not found")
            return None
        return super().send_head()

    def _inside(self, path: Path) -> Path | None:
        """`path` resolved (symlinks followed) when it exists inside the served folder, else None."""
        try:
            resolved = path.resolve(strict=True)
        except (OSError, ValueError, RuntimeError):  # missing, a NUL byte, a name too long, a symlink loop
            return None
        return resolved if resolved.is_relative_to(self.directory) else None


def make_server(out_dir: str | Path = "dashboards", host: str = "127.0.0.1", port: int = 8000) -> http.server.ThreadingHTTPServer:
    """A server for `out_dir` (port 0: any free port); call serve_forever() on it."""
    root = Path(out_dir)
    if not (root / "index.html").exists():
        raise UserError(f"no dashboards in {root} (render them first: snnsweep report <sweep>)")
    try:
        server = http.server.ThreadingHTTPServer((host, port), http.server.BaseHTTPRequestHandler)
    except OSError as exc:
        raise UserError(f"cannot serve on {host}:{port}: {exc.strerror or exc}") from None
    bound = str(server.server_address[0]).lower()
    handler = type("FolderHandler", (_FolderHandler,), {
        "allowed_hosts": frozenset({bound, host.lower(), *LOCAL_NAMES}),
        "any_ip_host": _is_ip(bound) and ipaddress.ip_address(bound).is_unspecified,
    })
    server.RequestHandlerClass = functools.partial(handler, directory=str(root.resolve()))
    return server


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
