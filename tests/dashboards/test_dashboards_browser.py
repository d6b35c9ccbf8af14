"""A real headless Chromium opens each page type (grid, TD3, Optuna, index, a study) of a rendered
site: no console errors or failed loads, plotly.js loaded from the file beside the pages, every
plot drawn with data (3D scenes through WebGL) and inside its card, even on a narrow window; the
grid's failed and pending cells, a one-point training curve and the study's comparison with the
paper as a reader sees them. One screenshot per page type is kept in test-artifacts/ (git-ignored)."""
from __future__ import annotations

from pathlib import Path

import pytest

import support.dashboards_data as data
from snnsweep.dashboards import site, study
from support.browser import CHROMIUM, Chromium, save_screenshot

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
    "study": ("studies/paper/index.html", 4, ["Table 1", "two-neuron: paper", "Δ points [95% CI]",
                                               "t = -39.63, p < 0.001", "Table 4", "Neuromorphic emulator"]),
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


# --- a pair of sweeps shaped like the paper-scale runs, as a researcher reads them --------------------

# What the page is made of, read in the browser after plotly.js drew it.
PAPER_PROBE = r"""
(() => {
  const plots = [...document.querySelectorAll('.js-plotly-plot')].map(el => {
    const fl = el._fullLayout || {};
    const axes = Object.keys(fl).filter(k => /^[xy]axis\d*$/.test(k));
    return {
      title: (fl.title || {}).text || '',
      scenes: Object.keys(fl).filter(k => /^scene\d*$/.test(k)).sort().map(k => fl[k].domain),
      sliders: (fl.sliders || []).filter(s => s.visible !== false).length,
      logTicks: [...el.querySelectorAll('.ytick text, .xtick text')].filter(t => {
        const ax = t.closest('.yaxislayer-above, .xaxislayer-above'); return !!ax; }).map(t => t.textContent),
      logAxes: axes.filter(k => fl[k].type === 'log').length,
      axisTitles: axes.map(k => ((fl[k].title || {}).text || '')).filter(Boolean),
      coloraxis: fl.coloraxis ? {cmin: fl.coloraxis.cmin, cmax: fl.coloraxis.cmax} : null,
      markerScales: (el._fullData || []).filter(t => t.marker && t.marker.showscale)
                       .map(t => ({cmin: t.marker.cmin, cmax: t.marker.cmax})),
      traces: (el._fullData || []).map(t => ({name: t.name || '', type: t.type, colour: (t.line || {}).color || '',
                                              hover: t.hovertemplate || '', fill: t.fill || '',
                                              text: Array.isArray(t.text) ? String(t.text[0] || '') : (t.text || '')})),
      annotationPx: (fl.annotations || []).map(a => (a.font || {}).size),
    };
  });
  const tables = [...document.querySelectorAll('table')].map(t => ({
    head: [...t.querySelectorAll('thead th')].map(th => th.textContent),
    rows: [...t.querySelectorAll('tbody tr')].map(tr => [...tr.children].map(td => td.textContent)),
    titles: [...t.querySelectorAll('tbody td')].map(td => td.title || ''),
    bold: [...t.querySelectorAll('td.best')].map(td => td.textContent),
    caption: (t.querySelector('caption') || {}).textContent || '',
    wrapScroll: t.parentElement.scrollWidth, wrapWidth: t.parentElement.clientWidth,
    wrapOverflow: getComputedStyle(t.parentElement).overflowX,
  }));
  const external = [...document.querySelectorAll('a[href], script[src], link[href], img[src], iframe, form')]
    .map(e => e.href || e.src || e.action || '').filter(u => u && !u.startsWith('file:') && !u.startsWith('data:')
      && !u.startsWith('blob:') && !u.startsWith('javascript:'));
  return {plots, tables, external,
          modebar: [...document.querySelectorAll('.modebar-btn')].map(b => b.getAttribute('data-title')),
          pageWidth: document.documentElement.scrollWidth, viewport: window.innerWidth};
})()
"""


@pytest.fixture(scope="module")
def paper_site(tmp_path_factory) -> Path:
    url = data.pair_database(tmp_path_factory)
    out = tmp_path_factory.mktemp("paper") / "dashboards"
    study.render_study(url, "paper", ["pair-*"], out)
    return out


@pytest.fixture(scope="module")
def slow_browser():
    """The paper-shaped pages hold several 3D scenes: on a loaded 2-core machine one page takes a minute."""
    with Chromium(timeout_s=240) as b:
        yield b


def _paper_page(browser, paper_site: Path, path: str, width: int = 1400):
    report = browser.load((paper_site / path).as_uri(), width=width, probe=PAPER_PROBE)
    save_screenshot(report, f"dashboard-paper-{path.split('/')[-2]}-{width}")
    assert report.errors == [], report.errors
    return report, report.probe


def _plot(probe, prefix: str) -> dict:
    return next(p for p in probe["plots"] if p["title"].startswith(prefix))


def _table(probe, caption: str) -> dict:
    return next(t for t in probe["tables"] if t["caption"].startswith(caption))


def _stays_on_the_machine(report, probe, site: Path) -> None:
    """(7) no share button, no link or script to the outside, every request inside the site's folder."""
    assert probe["modebar"], "the modebar was drawn"
    assert not [t for t in probe["modebar"] if "share" in (t or "").lower() or "cloud" in (t or "").lower()]
    assert probe["external"] == []
    root = site.resolve().as_uri()
    assert report.requests and all(u.startswith(root) or u.startswith("data:") for u in report.requests), [
        u for u in report.requests if not u.startswith(root)]


def test_paper_pair_study_page(paper_site, slow_browser):
    browser = slow_browser
    report, probe = _paper_page(browser, paper_site, "studies/paper/index.html")
    _stays_on_the_machine(report, probe, paper_site)
    # (4) Table 1: a row per simulation time in order, ours and the paper's per encoding, Δ with its CI, grids
    t1 = _table(probe, "Table 1")
    assert t1["head"] == ["simulation time", "one-neuron: ours", "one-neuron: paper", "one-neuron: Δ points [95% CI]",
                          "two-neuron: ours", "two-neuron: paper", "two-neuron: Δ points [95% CI]",
                          "combinations (ours)", "combinations (paper)"]
    assert [r[0] for r in t1["rows"]] == [str(t) for t in range(3, 11)]
    t3, t10 = t1["rows"][0], t1["rows"][-1]
    assert t3[2] == "12.46%" and t10[5] == "48.47%" and t3[7] == "36" and t10[8].startswith("361")
    assert t3[3].startswith(f"{float(t3[1][:-1]) - 12.46:+.2f} [") and t1["rows"][1][1] == "not run"
    assert any("sweep: pair-t3" in title for title in t1["titles"]) and any("sweep: pair-t10" in x for x in t1["titles"])
    # Fig. 4: one line per encoding across both sweeps' simulation times, in Table 1's chart's colours, with a band
    fig4, chart = _plot(probe, "Fig. 4"), _plot(probe, "Table 1 as a figure")
    means = {t["name"]: t for t in fig4["traces"] if t["name"].endswith(": mean")}
    assert sorted(means) == ["one-neuron: mean", "two-neuron: mean"]
    bands = [t["name"] for t in fig4["traces"] if t["fill"] == "toself"]
    assert bands == ["one-neuron: 25th–75th percentile", "two-neuron: 25th–75th percentile"]
    ours = {t["name"]: t["colour"] for t in chart["traces"]}
    assert means["one-neuron: mean"]["colour"] == ours["ours · one-neuron"] == ours["paper · one-neuron"]
    assert means["two-neuron: mean"]["colour"] == ours["ours · two-neuron"] != ours["ours · one-neuron"]
    # Fig. 3 on the study page, with its slider (two simulation times)
    fig3 = _plot(probe, "Fig. 3")
    assert len(fig3["scenes"]) == 2 and fig3["sliders"] == 1
    # (1) the emulator: the emulated return beside the retention, and the silent T = 3 said in words
    assert "pair-t3, T = 3: every one of the 72 scored models" in report.text and "never responds" in report.text
    emu = _table(probe, "Neuromorphic emulator")
    col = {h: i for i, h in enumerate(emu["head"])}
    silent = [r for r in emu["rows"] if r[col["T"]] == "3"]
    assert silent and all(r[col["emulated return (mean)"]] == "9.40" and r[col["retention (mean)"]] == "never responds"
                          for r in silent)
    assert "paper" not in emu["head"] and "not published" not in " ".join(" ".join(r) for r in emu["rows"])  # (8)
    scatter = _plot(probe, "Emulator · float vs emulated")
    assert scatter["markerScales"] == [{"cmin": 0, "cmax": 2}]  # retention centred at 1
    assert any(t["name"].startswith("emulated policy never responds") for t in scatter["traces"])
    points = [t for t in scatter["traces"] if t["name"] != "emulated = float"]
    assert points and all("training timing = reference" in t["text"] and "emulated with chip timing" in t["text"]
                          for t in points)  # (8) the hover tells the two timings apart
    # (2) every log axis: whole tick labels with the unit
    energy = _plot(probe, "Emulator · energy")
    assert energy["logAxes"] == 1
    ticks = [t for t in energy["logTicks"] if "nJ" in t]
    assert len(ticks) >= 3 and "20 nJ" in ticks and all(t.split()[0].replace(".", "").isdigit() for t in ticks)


def test_paper_pair_sweep_page_and_narrow_window(paper_site, slow_browser):
    browser = slow_browser
    report, probe = _paper_page(browser, paper_site, "pair-t3/index.html")
    _stays_on_the_machine(report, probe, paper_site)
    # (5) Table 1 beside the paper, without a ranking of one value
    t1 = _table(probe, "Table 1")
    assert t1["rows"] and t1["rows"][0][:3][2] == "12.46%" and t1["bold"] == []
    # (4) one simulation time: no slider, and the text does not promise one
    fig3 = _plot(probe, "Fig. 3")
    assert fig3["sliders"] == 0 and "slider" not in report.text
    # (1) all models the same emulated return: no retention colour scale, no Pareto front over them
    assert "never responds" in report.text
    assert not [p for p in probe["plots"] if "retention" in p["title"] or "reward vs energy" in p["title"]]
    # (8) labels: the full threshold label on every heatmap row, readable subplot titles, α = β as one column,
    # Pareto hovers naming their values
    heat = _plot(probe, "Heatmaps · reward")
    assert [a for a in heat["axisTitles"] if "θ" in a] == ["threshold θ (a.u.)"] * 2
    assert min(heat["annotationPx"]) >= 13
    top = _table(probe, "Top")
    assert "α = β" in top["head"] and "α" not in top["head"] and "β" not in top["head"]
    pareto = _plot(probe, "Reward vs spiking activity")
    assert all("<br>x: " not in t["hover"] and "<br>y: " not in t["hover"] for t in pareto["traces"])
    assert any("mean firing rate (%)" in t["hover"] for t in pareto["traces"])
    # (6) a 900 px window: the two 3D scenes stacked, the page no wider than the window, tables scroll in their card
    report, probe = _paper_page(browser, paper_site, "studies/paper/index.html", width=900)
    fig3 = _plot(probe, "Fig. 3")
    (a, b) = fig3["scenes"]
    assert a["x"][1] - a["x"][0] > 0.8 and b["x"][1] - b["x"][0] > 0.8 and a["y"][0] >= b["y"][1]
    assert probe["pageWidth"] <= probe["viewport"]
    wide = [t for t in probe["tables"] if t["wrapScroll"] > t["wrapWidth"]]
    assert wide and all(t["wrapOverflow"] == "auto" for t in wide)
