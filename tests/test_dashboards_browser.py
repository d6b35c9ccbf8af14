"""A real headless Chromium opens each page type (grid, TD3, Optuna, index, a study) of a rendered
site: no console errors or failed loads, plotly.js loaded from the file beside the pages, every
plot drawn with data (3D scenes through WebGL) and inside its card, even on a narrow window; the
grid's failed and pending cells, a one-point training curve and the study's comparison with the
paper as a reader sees them. One screenshot per page type is kept in test-artifacts/ (git-ignored)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent))
import dashboards_data as data  # noqa: E402
from browser import CHROMIUM, Chromium, save_screenshot  # noqa: E402
from snnsweep.dashboards import site, study  # noqa: E402

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (.ci/run installs Debian's chromium)"),
]

# page type -> (path under the site, figures it must draw at least, text it must show)
PAGES = {
    "grid": (f"{data.GRID}/index.html", 10, ["Table 1", "Best configurations", "Failed trials"]),
    "td3": (f"{data.TD3}/index.html", 4, ["Table 3", "Table 4", "t = "]),
    "optuna": (f"{data.OPTUNA}/index.html", 4, ["Optuna study", "Best configurations"]),
    "index": ("index.html", 0, [data.GRID, data.TD3, data.OPTUNA, "running", "completed", "Studies"]),
    "study": ("studies/paper/index.html", 4, ["Table 1", "two-neuron: paper", "Δ (points)", "t = -39.63, p < 0.001",
                                               "Table 4", "Neuromorphic emulator", "not published"]),
    "td3-short": (f"{data.SHORT_TD3}/index.html", 1, ["eval_every = 0", "1 pair"]),
    "optuna-pruned": (f"{data.PRUNED}/index.html", 0, ["5 of 5 finished: 3 completed, 2 pruned"]),
}


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> Path:
    url = data.shared_database(tmp_path_factory)
    out = tmp_path_factory.mktemp("browser") / "dashboards"
    for sweep in (data.GRID, data.TD3, data.OPTUNA, data.SHORT_TD3, data.PRUNED):
        site.render_sweep(url, sweep, out)
    study.render_study(url, "paper", [data.GRID, "td3-*"], out)
    return out


@pytest.fixture(scope="module")
def browser():
    with Chromium(timeout_s=60) as b:
        yield b


@pytest.mark.parametrize("kind", list(PAGES))
def test_page_loads_without_errors_and_draws_every_plot(kind, rendered, browser):
    path, min_plots, texts = PAGES[kind]
    report = browser.load((rendered / path).as_uri())
    shot = save_screenshot(report, f"dashboard-{kind}")
    assert report.errors == [], report.errors
    assert shot.stat().st_size > 10_000
    for t in texts:
        assert t in report.text, t
    assert len(report.plots) >= min_plots
    if min_plots:
        assert report.plotly_loaded
    for plot in report.plots:
        assert plot["traces"] > 0 and plot["points"] > 0, plot
        assert plot["svgs"] > 0, plot  # plotly.js drew it
        assert plot["right"] <= plot["card_right"] + 1, plot  # inside its card
        if plot["scenes"]:
            assert plot["canvases"] > 0, plot  # 3D scenes are WebGL canvases
    if kind == "grid":
        assert report.webgl
        assert sum(1 for p in report.plots if p["scenes"]) == 2  # one Fig. 3 per timing
        assert any(p["title"].startswith("Fig. 4") for p in report.plots)
    if kind == "td3":
        assert sum(1 for p in report.plots if p["title"].startswith("Fig. 6")) == 2
    if kind == "grid":  # failed and pending cells are marked, a plane with holes is still a surface
        heat = next(p for p in report.plots if p["title"].startswith("Heatmaps · reward"))
        assert {"failed", "not run yet (pending or running)"} <= set(heat["names"])
        assert any("mesh3d" in p["types"] for p in report.plots if p["scenes"])
    if kind == "td3-short":  # one training episode per seed: each variant's point is drawn
        curve = next(p for p in report.plots if "training return" in p["title"])
        assert curve["markers"] >= 3, curve
    if kind == "study":
        fig5 = next(p for p in report.plots if p["title"].startswith("Fig. 5"))
        assert {"ann", "snn-uniform", "snn-random"} <= set(fig5["names"])
        table1 = next(p for p in report.plots if p["title"].startswith("Table 1 as a figure"))
        assert {"paper · one-neuron", "paper · two-neuron"} <= set(table1["names"])


@pytest.mark.parametrize("kind", ["optuna", "grid", "study"])
def test_every_plot_fits_its_card_on_a_narrow_window(kind, rendered, browser):
    report = browser.load((rendered / PAGES[kind][0]).as_uri(), width=900)
    assert report.errors == [], report.errors
    assert report.plots
    for plot in report.plots:  # Optuna's slice plot was 300 px per parameter, wider than its card
        assert plot["right"] <= plot["card_right"] + 1, plot
