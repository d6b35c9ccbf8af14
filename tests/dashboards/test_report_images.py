"""Static images: every figure of a page as PNG and SVG, drawn by plotly.js in the system's headless
Chromium (`snnsweep report --images`, `snnsweep.dashboards.write_figure`); a missing browser is one
error line and nothing written."""
from __future__ import annotations

import os
import struct
from pathlib import Path

import plotly.graph_objects as go
import pytest

import support.dashboards_data as data
from snnsweep import results
from snnsweep.dashboards import grid, images, site
from snnsweep.dashboards.images import write_figure
from snnsweep.errors import UserError
from support.browser import CHROMIUM
from support.cli import run_cli
from support.paths import REPO

needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs it)")


def png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@needs_chromium
def test_write_figure_png_and_svg_show_the_data(tmp_path):
    fig = go.Figure(go.Scatter(x=[1, 2, 3], y=[3, 1, 2], mode="lines+markers", line={"color": "#ef553b"}))
    fig.update_layout(title="three points", height=400)
    png = write_figure(fig, tmp_path / "f.png")
    assert png_size(png) == (2 * images.WIDTH, 2 * 400)  # drawn at twice the pixels, for print
    pil = pytest.importorskip("PIL.Image")
    with pil.open(png) as im:
        colours = {c for _, c in im.convert("RGB").getcolors(1 << 20)}
    assert (0xEF, 0x55, 0x3B) in colours  # the line itself was drawn
    svg = write_figure(fig, tmp_path / "f.svg").read_text(encoding="utf-8")
    assert svg.startswith("<svg") and "three points" in svg and "rgb(239, 85, 59)" in svg
    with pytest.raises(UserError, match="suffix"):
        write_figure(fig, tmp_path / "f.jpg")


def test_slider_figure_becomes_one_image_per_step(db):
    t = results.load_trials(db, data.GRID)
    fig = grid.reward_surfaces(t[t["timing"] == "reference"])
    views = images.static_views(fig)
    assert [title.split("T = ")[1] for title, _ in views] == [str(x) for x in data.GRID_TIMES]
    for (_title, view), step in zip(views, fig.layout.sliders[0].steps):
        assert not view.layout.sliders
        assert [bool(tr.visible) for tr in view.data] == list(step.args[0]["visible"])
    names = [n for n, _ in images.figure_files([fig, go.Figure(layout={"title": "Fig. 4 · α and θ"})])]
    assert names[0].startswith("01-fig-3-reward-over-decay") and names[-1] == "04-fig-4-alpha-and-theta"


def test_missing_browser_is_one_line_and_nothing_is_written(db, tmp_path):
    env = {**os.environ, "PATH": str(tmp_path), images.BROWSER_ENV: ""}  # no chromium on this PATH
    for extra in ([], ["--browser", str(tmp_path / "no-chrome")]):
        out = tmp_path / ("dash" + "".join(extra[:1]))
        run = run_cli("report", data.TD3, "--images", "--db", db, "--out", str(out), *extra, env=env, timeout=120)
        assert run.returncode == 2
        (line,) = run.stderr.strip().splitlines()
        assert ("no Chromium or Chrome found" in line) if not extra else ("not found or not executable" in line)
        assert not out.exists()


@needs_chromium
@pytest.mark.slow
def test_report_images_writes_every_figure_of_the_page(db, tmp_path):
    out = tmp_path / "dash"
    run = run_cli("report", data.GRID, "--images", "--db", db, "--out", str(out), timeout=600)
    assert run.returncode == 0, run.stderr
    folder = out / data.GRID / "images"
    d = site._load_sweep_data(db, data.GRID)
    want = [n for n, _ in images.figure_files(site.figures_of(site.sweep_sections(d)))]
    assert sorted(p.stem for p in folder.glob("*.png")) == sorted(want) == sorted(p.stem for p in folder.glob("*.svg"))
    fig3 = [n for n in want if "fig-3" in n]
    assert len(fig3) == len(data.GRID_TIMES) * 2  # one image per simulation time, per timing
    for n in fig3:
        w, h = png_size(folder / f"{n}.png")
        assert (w, h) == (2 * images.WIDTH, 2 * 660)
        assert (folder / f"{n}.png").stat().st_size > 50_000  # a drawn WebGL scene, not a blank frame
    # a study's figures too
    run = run_cli("report", "--study", "s", data.TD3, data.SHORT_TD3, "--images", "--db", db, "--out", str(out),
                  timeout=600)
    assert run.returncode == 0, run.stderr
    shots = sorted(p.name for p in (out / "studies" / "s" / "images").glob("*.png"))
    assert any("fig-5" in s for s in shots)


def surface_pixels(png: Path) -> tuple[int, int]:
    """Coloured (surface and point) pixels of a two-scene figure's left and right scene."""
    np = pytest.importorskip("numpy")
    pil = pytest.importorskip("PIL.Image")
    with pil.open(png) as im:
        a = np.asarray(im.convert("RGB")).astype(int)
    h, w, _ = a.shape
    saturated = (a.max(axis=2) - a.min(axis=2)) > 60
    pink = (a[..., 0] > 240) & (a[..., 1] > 180) & (a[..., 2] > 170)  # the translucent solved-level plane
    s = (saturated & ~pink)[int(0.15 * h):int(0.9 * h)]
    return int(s[:, :int(0.45 * w)].sum()), int(s[:, int(0.47 * w):int(0.9 * w)].sum())


@needs_chromium
def test_3d_export_has_no_holes(tmp_path):
    """A scene's surface is the same picture whichever side of Fig. 3 it is drawn on: the exported T = 5 planes
    of docs/reproduction, once as they are and once with the encodings' planes swapped, under the translucent
    solved-level plane. Plotly.toImage draws every scene through one shared static WebGL context, and under
    SwiftShader the second scene lost the pixels where the first scene's surface lay nearer the camera (45% of
    the two-neuron surface missing in the committed fig3-surfaces-T5.png before it was drawn again)."""
    export = REPO / "docs" / "reproduction" / "cartpole-grid-reproduce.csv.gz"
    t = results.load_export(export)
    t5 = t[t["sim_time"] == 5]
    swapped = t5.assign(encoding=t5["encoding"].map({"one-neuron": "two-neuron", "two-neuron": "one-neuron"}))
    figs = [grid.reward_surfaces(f, solved_level=195.0) for f in (t5, swapped)]
    counts = []
    for i, drawn in enumerate(images.render_images(figs, ["png"], scale=1.0)):
        png = tmp_path / f"fig3-{i}.png"
        png.write_bytes(drawn["png"])
        counts.append(surface_pixels(png))
    (one_left, two_right), (two_left, one_right) = counts
    assert min(one_left, two_left) > 20_000, counts  # the surfaces were drawn at all
    assert abs(two_right - two_left) <= 0.05 * two_left, counts
    assert abs(one_right - one_left) <= 0.05 * one_left, counts


@needs_chromium
def test_3d_svg_holds_each_scene_as_a_picture():
    t = results.load_export(REPO / "docs" / "reproduction" /
                            "cartpole-grid-reproduce.csv.gz")
    fig = grid.reward_surfaces(t[t["sim_time"] == 3], solved_level=195.0)
    (drawn,) = images.render_images([fig], ["svg"], scale=1.0)
    svg = drawn["svg"].decode("utf-8")
    assert svg.startswith("<svg") and svg.count("<image") == 2 and "Fig. 3" in svg
