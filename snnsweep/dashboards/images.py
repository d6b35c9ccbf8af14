"""Static PNG and SVG images of the dashboards' figures, drawn by plotly.js in a headless Chromium.

No export package is needed: one Chromium process opens a generated page that loads the installed
plotly package's own plotly.js, draws each figure and hands back `Plotly.toImage`'s result, which
Chromium prints with `--dump-dom`. The same plotly.js as the pages draws the images, so they look
like the dashboards, 3D scenes included (WebGL through SwiftShader, no GPU needed).

    from snnsweep.dashboards.images import write_figure
    write_figure(fig, "fig5.png")             # or .svg
    write_figures({"fig5": fig}, "images/")    # several at once: one browser start

The browser is found as $SNNSWEEP_BROWSER, else `chromium`, `chromium-browser`, `google-chrome` or
`google-chrome-stable` on PATH; `browser=` names one. None found: one UserError line saying so.
"""
from __future__ import annotations

import base64
import html
import json
import os
import re
import shutil
import signal
import subprocess
import tempfile
import urllib.parse
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import plotly.graph_objects as go
import plotly.offline

from snnsweep.errors import UserError
from snnsweep.files import write_atomic

BROWSER_ENV = "SNNSWEEP_BROWSER"
BROWSER_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
FORMATS = ("png", "svg")
WIDTH = 1200  # pixels of a figure whose layout leaves the width to the page
BATCH = 12  # figures per browser process: 3D scenes hold WebGL contexts, a browser gives a page ~16
TIMEOUT_S = 300
CHROMIUM_TMPDIR_MAX = 48  # characters: its socket folder and name (~45) must fit a Unix socket path (107 bytes)

FLAGS = ["--headless", "--disable-gpu", "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--no-first-run",
         "--no-default-browser-check", "--disable-background-networking", "--disable-component-update",
         "--disable-sync", "--disable-extensions", "--mute-audio", "--virtual-time-budget=600000", "--dump-dom"]


def find_browser(browser: str | None = None) -> str:
    """The Chromium (or Chrome) binary to draw with; UserError naming what was looked for if none."""
    named = browser or os.environ.get(BROWSER_ENV)
    if named:
        path = shutil.which(named)
        if path is None:
            raise UserError(f"browser {named!r} not found or not executable (needed for images)")
        return path
    for name in BROWSER_NAMES:
        path = shutil.which(name)
        if path:
            return path
    raise UserError(f"no Chromium or Chrome found for images (looked for {', '.join(BROWSER_NAMES)} on PATH): "
                    f"install one (Debian: apt-get install chromium) or name it with --browser PATH or ${BROWSER_ENV}")


def title_of(fig: go.Figure) -> str:
    text = fig.layout.title.text or ""
    return re.sub(r"<[^>]+>", " ", text).strip()


def slug(text: str, limit: int = 70) -> str:
    s = re.sub(r"[^a-z0-9]+", "-", text.lower().replace("α", "alpha").replace("θ", "theta")).strip("-")
    return s[:limit].rstrip("-") or "figure"


def static_views(fig: go.Figure) -> list[tuple[str, go.Figure]]:
    """A figure as still images: one per slider step (Fig. 3's simulation times), with that step's
    traces shown and its title, the slider itself left out; a figure without a slider as it is."""
    sliders = fig.layout.sliders or ()
    steps = sliders[0].steps if sliders else ()
    if not steps or any(s.method not in ("update", "restyle") for s in steps):
        return [(title_of(fig), fig)]
    views = []
    for step in steps:
        view = go.Figure(fig)
        view.layout.sliders = ()
        visible = step.args[0].get("visible") if step.args else None
        if visible is not None:
            for trace, v in zip(view.data, visible):
                trace.visible = bool(v)
        if step.method == "update" and len(step.args) > 1 and "title.text" in step.args[1]:
            view.layout.title.text = step.args[1]["title.text"]
        views.append((title_of(view), view))
    return views


def has_scenes(fig: go.Figure) -> bool:
    """Whether the figure draws 3D scenes (WebGL)."""
    return any(k.startswith("scene") for k in fig.layout.to_plotly_json()) or any(
        getattr(t, "scene", None) is not None for t in fig.data)


_PAGE = """<!DOCTYPE html><html><head><meta charset="utf-8"><script src="plotly.min.js"></script></head>
<body><div id="work"></div><pre id="out">pending</pre>
<script type="application/json" id="jobs">JOBS</script><script>
(async () => {
  const jobs = JSON.parse(document.getElementById('jobs').textContent);
  const out = [];
  for (const j of jobs) {
    const div = document.createElement('div');
    div.style.width = j.width + 'px';
    document.getElementById('work').appendChild(div);
    try {
      const img = {};
      if (j.gl) {
        // 3D scenes: drawn as on a page, each scene in its own WebGL context, then read back by
        // Plotly's own SVG snapshot. Plotly.toImage draws every scene of a figure through one shared
        // static context, and under SwiftShader a translucent surface there (the solved-level plane)
        // punched holes into the other surfaces of the figure's second scene.
        await Plotly.newPlot(div, j.fig.data, j.fig.layout, {plotGlPixelRatio: j.scale, displayModeBar: false});
        const svg = Plotly.Snapshot.toSVG(div);
        for (const f of j.formats) {
          img[f] = f === 'svg' ? 'data:image/svg+xml,' + encodeURIComponent(svg)
            : await Plotly.Snapshot.svgToImg({svg: svg, format: f, width: j.width, height: j.height, scale: j.scale,
                                              canvas: document.createElement('canvas'), promise: true});
        }
      } else {
        await Plotly.newPlot(div, j.fig.data, j.fig.layout, {staticPlot: true});
        for (const f of j.formats) {
          img[f] = await Plotly.toImage(div, {format: f, width: j.width, height: j.height, scale: f === 'png' ? j.scale : 1});
        }
      }
      out.push({images: img});
    } catch (e) {
      out.push({error: String((e && e.message) || e)});
    }
    Plotly.purge(div);
    div.remove();
  }
  document.getElementById('out').textContent = JSON.stringify(out);
})();
</script></body></html>"""


def _decode(data_url: str) -> bytes:
    head, _, body = data_url.partition(",")
    if ";base64" in head:
        return base64.b64decode(body)
    return urllib.parse.unquote(body).encode("utf-8")


def render_images(figures: Sequence[go.Figure], formats: Sequence[str] = FORMATS, *, browser: str | None = None,
                  scale: float = 2.0) -> list[dict[str, bytes]]:
    """Each figure drawn as `formats` (png: `scale` x its pixel size; svg: vector), in the figures' order."""
    bad = [f for f in formats if f not in FORMATS]
    if bad:
        raise UserError(f"unknown image format {bad[0]!r}; expected one of {', '.join(FORMATS)}")
    exe = find_browser(browser)
    out: list[dict[str, bytes]] = []
    for i in range(0, len(figures), BATCH):
        out += _render_batch(exe, figures[i:i + BATCH], formats, scale)
    return out


def _render_batch(exe: str, figures: Sequence[go.Figure], formats: Sequence[str], scale: float) -> list[dict[str, bytes]]:
    jobs = []
    for fig in figures:
        spec = json.loads(fig.to_json())
        layout = spec.setdefault("layout", {})
        width = int(layout.get("width") or WIDTH)
        height = int(layout.get("height") or 450)
        jobs.append({"fig": spec, "width": width, "height": height, "formats": list(formats), "scale": scale,
                     "gl": has_scenes(fig)})
    payload = json.dumps(jobs).replace("</", "<\\/")  # no "</script>" inside the JSON block
    with tempfile.TemporaryDirectory(prefix="snnsweep-images-") as tmp:
        folder = Path(tmp)
        (folder / "plotly.min.js").write_text(plotly.offline.get_plotlyjs(), encoding="utf-8")
        page = folder / "export.html"
        page.write_text(_PAGE.replace("JOBS", payload), encoding="utf-8")
        cmd = [exe, *FLAGS, f"--user-data-dir={folder / 'profile'}"]
        if hasattr(os, "geteuid") and os.geteuid() == 0:
            cmd.append("--no-sandbox")  # Chromium refuses to start as root with its sandbox
        try:  # its own process group: Chromium's helper processes are ended with it, whatever ends the draw
            # TMPDIR inside the folder: what Chromium puts in the temp dir goes with the folder, even if it is killed;
            # not where the folder's path is long: Chromium's Unix sockets live there, and a socket path holds 107 bytes
            env = {**os.environ, "TMPDIR": str(folder)} if len(str(folder)) <= CHROMIUM_TMPDIR_MAX else None
            proc = subprocess.Popen([*cmd, page.as_uri()], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                    start_new_session=True, env=env)
        except OSError as exc:
            raise UserError(f"cannot start {exe} to draw the images: {exc.strerror or exc}") from None
        try:
            stdout, stderr = proc.communicate(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            _end_group(proc)
            raise UserError(f"{exe} did not finish drawing the images within {TIMEOUT_S} s") from None
        except BaseException:  # Ctrl-C or SIGTERM (KeyboardInterrupt): no browser left running, no temp folder
            _end_group(proc)
            raise
    m = re.search(r'<pre id="out">(.*?)</pre>', stdout, re.S)
    if m is None or m.group(1) == "pending":
        last = (stderr.strip().splitlines() or ["no output"])[-1]
        raise UserError(f"{exe} drew no images (exit {proc.returncode}): {last[:300]}")
    results = json.loads(html.unescape(m.group(1)))
    images = []
    for fig, res in zip(figures, results):
        if "error" in res:
            raise UserError(f"plotly.js could not draw {title_of(fig) or 'a figure'!r}: {res['error']}")
        images.append({f: _decode(url) for f, url in res["images"].items()})
    return images


def _end_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    proc.communicate()


def write_figures(figures: Mapping[str, go.Figure] | Iterable[tuple[str, go.Figure]], folder: str | Path,
                  formats: Sequence[str] = FORMATS, *, browser: str | None = None, scale: float = 2.0) -> list[Path]:
    """Write `<folder>/<name>.<format>` for every (name, figure); all are drawn before any file is written."""
    items = list(figures.items() if isinstance(figures, Mapping) else figures)
    drawn = render_images([f for _, f in items], formats, browser=browser, scale=scale)
    paths = []
    for (name, _), imgs in zip(items, drawn):
        for fmt, data in imgs.items():
            path = Path(folder) / f"{name}.{fmt}"
            write_atomic(path, data)
            paths.append(path)
    return paths


def write_figure(fig: go.Figure, path: str | Path, *, browser: str | None = None, scale: float = 2.0) -> Path:
    """Write one figure as PNG or SVG, chosen by the suffix of `path`."""
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower()
    if fmt not in FORMATS:
        raise UserError(f"{path}: the image format comes from the suffix, one of .{', .'.join(FORMATS)}")
    (data,) = render_images([fig], [fmt], browser=browser, scale=scale)
    write_atomic(path, data[fmt])
    return path


def figure_files(figures: Iterable[go.Figure]) -> list[tuple[str, go.Figure]]:
    """Numbered file names for a page's figures, in page order, every slider step its own image."""
    out = []
    for fig in figures:
        for title, view in static_views(fig):
            out.append((f"{len(out) + 1:02d}-{slug(title)}", view))
    return out


def write_page_images(figures: Iterable[go.Figure], folder: str | Path, *, browser: str | None = None,
                      formats: Sequence[str] = FORMATS) -> list[Path]:
    """Every figure of a page into `folder`; images of an earlier render that this one does not
    produce are removed (the folder holds only what the page shows now)."""
    folder = Path(folder)
    paths = write_figures(figure_files(figures), folder, formats, browser=browser)
    keep = {p.name for p in paths}
    for old in folder.glob("*"):
        if old.suffix.lstrip(".") in FORMATS and old.name not in keep:
            old.unlink()
    return paths
