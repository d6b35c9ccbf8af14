"""SIGTERM while `report --images` draws: the command ends (exit 130) and leaves neither its temporary
folder nor a Chromium process behind. The real CLI, the real Chromium, a private TMPDIR."""
from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import pytest

from support.cli import cli_argv
from support.reliability_data import BIG, big_grid_db

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300),
              pytest.mark.skipif(shutil.which("chromium") is None, reason="Chromium is not installed")]


def _browsers_using(folder: Path) -> list[int]:
    """Processes whose command line names `folder` (Chromium's --user-data-dir lies in it)."""
    found = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if str(folder).encode() in (proc / "cmdline").read_bytes():
                    found.append(int(proc.name))
            except OSError:
                pass
    return found


def test_sigterm_while_drawing_images_leaves_no_temp_folder_and_no_browser(tmp_path: Path) -> None:
    db = big_grid_db(str(tmp_path / "r.db"), episodes=110, side=3)
    tmp = Path(tempfile.mkdtemp(prefix="snnt-", dir="/tmp"))  # short, as $TMPDIR usually is (Chromium's sockets)
    proc = subprocess.Popen(cli_argv("report", BIG, "--images", "--db", db, "--out", str(tmp_path / "dash")),
                            env={**os.environ, "TMPDIR": str(tmp)}, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 200
    while not _browsers_using(tmp) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert _browsers_using(tmp), "no browser started"
    time.sleep(0.5)  # the browser's helper processes are up too
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, (proc.returncode, err[-2000:])
    time.sleep(0.5)  # a killed process group's last members are reaped by init
    left = _browsers_using(tmp)
    for pid in left:  # the test's own cleanup, so a failure leaves nothing running either
        os.kill(pid, signal.SIGKILL)
    leftovers = [p.name for p in tmp.iterdir()]
    shutil.rmtree(tmp, ignore_errors=True)
    assert left == [] and leftovers == []
