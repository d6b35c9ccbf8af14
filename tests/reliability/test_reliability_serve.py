"""`snnsweep serve` stays inside its folder: symlinks out of it, FIFOs, bad paths and foreign Host headers
are refused with a 4xx, and nothing prints a traceback. The real CLI in a child process, on loopback."""
from __future__ import annotations

import http.client
import os
import signal
import subprocess
from pathlib import Path

import pytest

from support.cli import cli_argv
from support.processes import default_sigint

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def served(tmp_path: Path):
    """A dashboards folder with traps in it, served by `snnsweep serve`: yields (port, folder); after the
    test, the server's stderr is checked for tracebacks."""
    site, outside = tmp_path / "dash", tmp_path / "outside"
    (site / "page").mkdir(parents=True)
    outside.mkdir()
    (site / "index.html").write_text("<p>index</p>")
    (site / "page" / "index.html").write_text("<p>page</p>")
    (outside / "secret.txt").write_text("SECRET")
    (outside / "index.html").write_text("<p>SECRET index</p>")
    (site / "leak.txt").symlink_to(outside / "secret.txt")        # a file symlink out of the folder
    (site / "etc-link").symlink_to(outside)                       # a folder symlink out of it (/etc-link/shadow)
    (site / "alias.html").symlink_to(site / "page" / "index.html")  # a symlink that stays inside: served
    (site / "nolist").mkdir()
    (site / "nolist" / "index.html").symlink_to(outside / "index.html")  # a folder whose index escapes
    os.mkfifo(site / "pipe")                                      # opening it would block a server thread
    # Ctrl-C's default action in the server: started from a background job it would inherit SIGINT ignored,
    # and the SIGINT below would leave it running until the kill
    proc = subprocess.Popen(cli_argv("serve", "--out", str(site), "--port", "0"), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=default_sigint)
    try:
        line = proc.stdout.readline()
        assert line.startswith("serving "), line + proc.stderr.read()
        port = int(line.split("http://127.0.0.1:")[1].split("/")[0])
        yield port, site
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            _, err = proc.communicate()
            raise AssertionError(f"snnsweep serve did not stop on Ctrl-C within 20 s: {err[-2000:]}") from None
    assert proc.returncode == 0 and "Traceback" not in err and "Exception" not in err, (proc.returncode, err)


def _get(port: int, path: str, host: str | None = None) -> tuple[int, bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        conn.putrequest("GET", path, skip_host=True)
        conn.putheader("Host", host if host is not None else f"127.0.0.1:{port}")
        conn.endheaders()
        r = conn.getresponse()
        return r.status, r.read()
    finally:
        conn.close()


def test_serve_answers_only_files_inside_its_folder(served) -> None:
    port, _ = served
    assert _get(port, "/") == (200, b"<p>index</p>")
    assert _get(port, "/alias.html") == (200, b"<p>page</p>")
    assert _get(port, "/page/")[0] == 200
    for path in ("/leak.txt", "/etc-link/secret.txt", "/etc-link/", "/etc-link", "/nolist/", "/pipe",
                 "/../outside/secret.txt", "/%2e%2e/outside/secret.txt", "/missing.html"):
        status, body = _get(port, path)
        assert status == 404 and b"SECRET" not in body, (path, status, body[:200])


def test_serve_refuses_a_host_that_is_not_the_bound_address_or_localhost(served) -> None:
    port, _ = served
    assert _get(port, "/", f"localhost:{port}")[0] == 200
    assert _get(port, "/", "127.0.0.1")[0] == 200
    for host in (f"evil.example:{port}", "rebind.attacker.test", f"10.0.0.1:{port}", ""):
        status, body = _get(port, "/", host)
        assert status == 421 and b"index" not in body, (host, status)


def test_serve_answers_bad_paths_with_a_4xx_and_no_traceback(served) -> None:
    port, _ = served
    for path in ("/%00", "/%00/index.html", "/a%00b", "/" + "x" * 5000, "/" + "/".join(["d"] * 3000),
                 "/%ff%fe"):
        status, _ = _get(port, path)
        assert 400 <= status < 500, (path, status)
    assert _get(port, "/")[0] == 200  # and it still serves
