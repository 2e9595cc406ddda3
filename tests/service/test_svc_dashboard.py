"""The dashboard in a real headless Chromium, and ``casrl report``, on a finished smoke experiment.

The experiment is real: submitted over HTTP to a uvicorn server and run by a real
``casrl worker --burst`` (casrl and PETS, 2 seeds, a 2x2 evaluation grid).  The browser
is Debian's ``chromium`` driven by Selenium through the system ``chromedriver``; the
network is closed, so plotly.js must come from the service itself.

Set ``CASRL_DASHBOARD_SCREENSHOT=docs/img/dashboard.png`` to keep the screenshot.

The committed study of 8 methods and the oracle (``docs/data/study/cartpole``, imported as ``casrl import``
does) is read at 1400 px too: every chart's labels inside the chart, no two of its texts
overlapping, every method drawn, and the summary's cells the same strings as
``summary.md`` and the terminal's table.  Set
``CASRL_DASHBOARD_STUDY_SCREENSHOT=docs/img/dashboard-study.png`` to keep that page.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import contextlib
import io
import json
import random

import httpx
import pytest
import redis
import uvicorn
from rich.console import Console

from casrl.registry import available_envs, available_methods
from service.api.app import create_app
from service.core.settings import Settings
from service.core import db as dbmod
from service.core.db import migrate
from service.cli.tables import summary_table
from service.core.db import Database
from service.results.palette import color
from service.results.summary_table import cell
from service.results.transfer import import_export
from svc_helpers import ROOT, TINY, make_settings, require_or_skip, settings_env, start_worker, stop_process, wait_until, free_port

pytestmark = pytest.mark.timeout(180)

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = "/usr/bin/chromedriver" if os.path.exists("/usr/bin/chromedriver") else shutil.which("chromedriver")
SPEC = {
    "name": "dashboard-smoke",
    "env": "cartpole",
    "methods": ["casrl", "pets"],
    "seeds": 2,
    "episodes": 3,
    "overrides": {k: v for k, v in TINY.items() if k != "eval.grid_size"},
    "grid": {"size": {"l": 2, "p_m": 2}},
    "resources": {"threads": 1},
}




STUDY = ROOT / "docs" / "data" / "study" / "cartpole"


@contextlib.contextmanager
def serving(settings: Settings) -> Iterator[str]:
    """The API on a free port in this process (uvicorn in a thread); yields its URL."""
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning",
                                        timeout_graceful_shutdown=1))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: srv.started, timeout=20, what="uvicorn")
        yield f"http://127.0.0.1:{port}"
    finally:
        srv.should_exit = True
        thread.join(timeout=10)


@pytest.fixture(scope="module")
def study(tmp_path_factory: pytest.TempPathFactory, redis_run_url: str) -> Iterator[tuple[str, str]]:
    """(API URL, experiment id) of the committed cart-pole study (8 methods and the oracle), imported into a fresh store."""
    tmp = tmp_path_factory.mktemp("study")
    url = f"sqlite:///{tmp / 'casrl.db'}"
    migrate(dbmod.get_engine(url))
    result = import_export(Database.from_url(url), STUDY)
    with serving(make_settings(tmp, url, redis_run_url)) as api:
        yield api, result.experiment_id


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory, redis_run_url: str) -> Iterator[tuple[str, str, Settings]]:
    """(API URL, experiment id, settings) of a smoke experiment that real workers finished."""
    REDIS_URL = redis_run_url  # this run's own leased db
    client = redis.Redis.from_url(REDIS_URL)
    client.flushdb()
    tmp = tmp_path_factory.mktemp("dashboard")
    url = f"sqlite:///{tmp / 'casrl.db'}"
    migrate(dbmod.get_engine(url))
    settings = make_settings(tmp, url, REDIS_URL)
    try:
        with serving(settings) as api:
            exp = httpx.post(f"{api}/experiments", json=SPEC, timeout=60).json()
            worker = start_worker(settings, "--burst")
            assert worker.wait(timeout=150) == 0, stop_process(worker)
            stop_process(worker)
            status = httpx.get(f"{api}/experiments/{exp['id']}").json()["progress"]
            assert status["status"] == "finished", status
            yield api, exp["id"], settings
    finally:
        client.flushdb()


def test_smoke_results_are_complete(finished: tuple[str, str, Settings]) -> None:
    api, exp_id, _ = finished
    curves = httpx.get(f"{api}/experiments/{exp_id}/curves").json()
    assert {m["method"] for m in curves["methods"]} == {"casrl", "pets"}
    assert all(m["n"] == [2, 2, 2] and m["complete_through"] == 2 for m in curves["methods"])
    heat = httpx.get(f"{api}/experiments/{exp_id}/heatmap").json()
    assert (heat["x"]["name"], heat["y"]["name"]) == ("l", "p_m") and heat["fixed"] == {"c_m": 0.6}
    assert all(m["n"] == [[2, 2], [2, 2]] for m in heat["methods"])
    me = httpx.get(f"{api}/experiments/{exp_id}/model-error").json()
    casrl = {m["method"]: m for m in me["methods"]}["casrl"]
    assert casrl["phases"]["adapt"]["mse_safe"]["n"] == 2 and casrl["phases"]["adapt"]["mse_safe"]["mean"] > 0


def test_report_saves_every_figure(finished: tuple[str, str, Settings], tmp_path: Path) -> None:
    api, exp_id, settings = finished
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "service.cli", "report", exp_id, "--out", str(out)], cwd=ROOT,
                          env=settings_env(settings, CASRL_API_URL=api), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    names = {p.name for p in out.iterdir()}
    for stem in ("curves-adapt", "curves-model-error", "heatmap-return", "heatmap-violation_rate", "model-error"):
        assert {f"{stem}.png", f"{stem}.svg"} <= names, names
        assert (out / f"{stem}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert b"<svg" in (out / f"{stem}.svg").read_bytes()[:2000]
    assert {"summary.json", "curves.json", "model-error.json"} <= names
    missing = subprocess.run([sys.executable, "-m", "service.cli", "report", "exp_0000000000000000", "--out", str(tmp_path / "x")],
                             cwd=ROOT, env=settings_env(settings, CASRL_API_URL=api), capture_output=True, text=True, timeout=60)
    assert missing.returncode == 1 and "404" in missing.stderr
    # an id the API does not know: its one-line message, no traceback
    status = subprocess.run([sys.executable, "-m", "service.cli", "status", "exp_0000000000000000"], cwd=ROOT,
                            env=settings_env(settings, CASRL_API_URL=api), capture_output=True, text=True, timeout=60)
    assert status.returncode == 1 and status.stderr.strip().splitlines() == [
        "casrl status: HTTP 404: no experiment exp_0000000000000000"], status.stderr


def test_report_from_the_store_says_nothing_but_its_files(finished: tuple[str, str, Settings], tmp_path: Path) -> None:
    """``casrl report --store`` (the README's rebuild command) prints its files and no warning (it printed 11)."""
    _, exp_id, settings = finished
    out = tmp_path / "report"
    proc = subprocess.run([sys.executable, "-m", "service.cli", "report", exp_id, "--store", "--out", str(out)], cwd=ROOT,
                          env=settings_env(settings), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    files = proc.stdout.splitlines()
    assert "Warning" not in proc.stderr and proc.stderr.strip().splitlines() == [f"{len(files)} files in {out}"], proc.stderr
    assert len(files) == 17  # 5 JSON answers, 2 tables, 5 figures in 2 formats


def _browser(profile: Path):  # type: ignore[no-untyped-def]
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--window-size=1400,2600"):
        opts.add_argument(arg)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


def test_dashboard_in_headless_chromium(finished: tuple[str, str, Settings], tmp_path: Path) -> None:
    if CHROMIUM is None or CHROMEDRIVER is None:
        require_or_skip("needs Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)")
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    api, exp_id, _ = finished
    profile = tmp_path / "profile"
    profile.mkdir()
    driver = _browser(profile)
    try:
        wait = WebDriverWait(driver, 30)
        driver.get(f"{api}/")
        link = wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, f'#experiments tr[data-id="{exp_id}"] a'))
        row = driver.find_element(By.CSS_SELECTOR, f'#experiments tr[data-id="{exp_id}"]').text
        assert "dashboard-smoke" in row and "finished" in row and "100%" in row
        assert driver.execute_script("return typeof Plotly") == "object"  # served by the service, not a CDN
        link[0].click()

        def plotted(d):  # type: ignore[no-untyped-def]
            return d.execute_script(
                """const c = document.getElementById('curves-plot'), h = document.getElementById('heatmap-plot');
                   if (!c || !c.data || !h || !h.data) return null;
                   return {curves: c.data.filter(t => t.fill !== 'toself').map(t => [t.name, t.y.filter(v => v !== null).length]),
                           colors: c.data.filter(t => t.fill !== 'toself').map(t => [t.legendgroup, t.line.color]),
                           bands: c.data.filter(t => t.fill === 'toself').length,
                           heat: h.data.map(t => [t.name, t.z.flat().filter(v => v !== null).length]),
                           svg: document.querySelectorAll('#curves-plot .main-svg .scatterlayer .trace').length +
                                document.querySelectorAll('#heatmap-plot .main-svg .hm').length}""")

        seen = wait.until(plotted)
        assert sorted(seen["curves"]) == [["casrl (n≤2)", 3], ["pets (n≤2)", 3]], seen
        # the figures' colours, from GET /methods: CASRL red, PETS blue
        catalog = httpx.get(f"{api}/methods", timeout=10).json()
        assert sorted(seen["colors"]) == [["casrl", color("casrl")], ["pets", color("pets")]] == [
            [m["name"], m["color"]] for m in catalog["methods"] if m["name"] in ("casrl", "pets")], seen
        assert color("casrl") == "#d62728"
        assert {m["name"] for m in catalog["methods"]} == set(available_methods()) and catalog["envs"] == available_envs()
        assert seen["bands"] == 2 and sorted(seen["heat"]) == [["casrl", 4], ["pets", 4]] and seen["svg"] >= 4
        summary = wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, "#summary tbody tr"))
        assert {r.text.split()[1] for r in summary} == {"casrl", "pets"}
        cost = {r.text.split()[1]: r.text.split()[2:] for r in driver.find_elements(By.CSS_SELECTOR, "#cost tbody tr")}
        assert set(cost) == {"casrl", "pets"} and all(float(v[0]) >= float(v[1]) > 0 and v[2:] == ["0", "0"]
                                                      for v in cost.values()), cost  # 2 seeds: spent >= per job
        assert driver.find_element(By.ID, "cost-left").text.startswith("nothing left: every job finished")
        jobs = driver.find_elements(By.CSS_SELECTOR, "#jobs tbody tr")
        assert len(jobs) == 4 and all(j.get_attribute("data-status") == "finished" for j in jobs)
        wait.until(lambda d: "on" in d.find_element(By.ID, "live").get_attribute("class"))  # following the SSE stream
        height = driver.execute_script(
            "return Math.ceil(document.querySelector('main').getBoundingClientRect().bottom + window.outerHeight - window.innerHeight)")
        driver.set_window_size(1400, min(4000, int(height) + 16))  # the whole page, no blank tail
        shot = tmp_path / "dashboard.png"
        driver.save_screenshot(str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        keep = os.environ.get("CASRL_DASHBOARD_SCREENSHOT")
        if keep:
            Path(keep).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shot, keep)
        # a new seed on a queue no worker serves: its jobs stay unfinished (a finished seed's run would be reused),
        # and a method with no finished job in this experiment has no estimate
        waiting = httpx.post(f"{api}/experiments", json={**SPEC, "name": "dashboard-waiting", "seeds": [7],
                                                         "resources": {"threads": 1, "queue": "unserved"}}, timeout=60).json()
        driver.get(f"{api}/#/experiments/{waiting['id']}")
        wait.until(lambda d: "dashboard-waiting" in d.find_element(By.TAG_NAME, "h1").text)
        left = wait.until(lambda d: [e.text for e in d.find_elements(By.ID, "cost-left") if e.text.startswith("2 unfinished")])
        assert left[0].startswith("2 unfinished jobs: 2 without an estimate (no finished job of their method yet)"), left
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
    finally:
        driver.quit()


# ------------------------------------------------------------------ the committed study at 1400 px

#: every text of a chart, with its box and what kind of text it is
CHART_TEXTS = """
const gd = document.getElementById(arguments[0]);
const box = gd.getBoundingClientRect();
const texts = [];
for (const t of gd.querySelectorAll('.main-svg text')) {
  const r = t.getBoundingClientRect();
  const style = getComputedStyle(t);
  if (!t.textContent.trim() || r.width === 0 || r.height === 0 || style.display === 'none' || style.visibility === 'hidden'
      || Number(style.opacity) === 0) continue;
  const tick = t.closest('g[class$="tick"]'); // xtick, x2tick, ytick, ... (a colour bar's too)
  texts.push({text: t.textContent, left: r.left, right: r.right, top: r.top, bottom: r.bottom,
              kind: tick ? 'tick' : t.closest('.legend') ? 'legend' : t.closest('.annotation') ? 'annotation'
                  : t.closest('.colorbar') ? 'colorbar' : 'title'});
}
return {box: {left: box.left, right: box.right, top: box.top, bottom: box.bottom}, texts};
"""


#: px that two texts other than tick labels keep between them: titles closer than this touch (the 8 heatmap
#: titles side by side were 7 px apart at 1400 px), where tick labels only must not overlap
TITLE_GAP = 8.0


def _overlap(a: dict, b: dict) -> bool:
    gap = TITLE_GAP if a["kind"] != "tick" and b["kind"] != "tick" else -0.5
    return (min(a["right"], b["right"]) - max(a["left"], b["left"]) > -gap
            and min(a["bottom"], b["bottom"]) - max(a["top"], b["top"]) > -gap)


def _check_chart(driver, plot_id: str) -> list[dict]:  # type: ignore[no-untyped-def]
    """Every text of the chart inside the chart's box, no two overlapping, titles :data:`TITLE_GAP` apart; returns the texts."""
    got = driver.execute_script(CHART_TEXTS, plot_id)
    box, texts = got["box"], got["texts"]
    assert texts, plot_id
    clipped = [t["text"] for t in texts if t["left"] < box["left"] - 1 or t["right"] > box["right"] + 1
               or t["top"] < box["top"] - 1 or t["bottom"] > box["bottom"] + 1]
    assert clipped == [], (plot_id, clipped, box)
    touching = [(a["text"], b["text"]) for i, a in enumerate(texts) for b in texts[i + 1:] if _overlap(a, b)]
    assert touching == [], (plot_id, touching)
    return texts


def _table_cells(text: str, method: str) -> list[str]:
    """The cells of ``method``'s row of a rendered table (markdown ``|`` or rich's ``│``)."""
    sep = "│" if "│" in text else "|"
    row = next(line for line in text.splitlines() if f"{sep} {method} " in line)
    return [c.strip() for c in row.strip().strip(sep).split(sep)]


def test_the_study_reads_at_1400px(study: tuple[str, str], tmp_path: Path) -> None:
    """The committed study (8 methods and the oracle): one statistic in the three renderings, and every chart
    readable at 1400 px."""
    if CHROMIUM is None or CHROMEDRIVER is None:
        require_or_skip("needs Debian's chromium and chromium-driver (apt-get install -y chromium chromium-driver)")
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    api, exp_id = study
    summary = httpx.get(f"{api}/experiments/{exp_id}/summary", timeout=60).json()
    methods = [m["method"] for m in summary["methods"]]
    assert len(methods) == 9 and "oracle" in methods
    markdown = httpx.get(f"{api}/experiments/{exp_id}/summary.md", timeout=60).text
    markdown, ceiling_md = markdown.split("## Read against the ceiling")
    terminal = io.StringIO()
    Console(file=terminal, width=10_000).print(summary_table(summary))

    profile = tmp_path / "profile"
    profile.mkdir()
    driver = _browser(profile)
    try:
        wait = WebDriverWait(driver, 60)
        driver.get(f"{api}/#/experiments/{exp_id}")
        ready = """const ids = ['curves-plot', 'heatmap-plot', 'model-error-plot'];
                   return ids.every(i => { const e = document.getElementById(i); return e && e.data && e._fullLayout; })
                          && document.querySelectorAll('#summary tbody tr').length === 9"""
        wait.until(lambda d: d.execute_script(ready))

        # one statistic: the dashboard's cells are summary.md's and the terminal's, character for character
        for method in methods:
            shown = [td.text for td in driver.find_elements(By.CSS_SELECTOR, f'#summary tr[data-method="{method}"] td[data-stat]')]
            assert shown == _table_cells(markdown, method)[3:8] == _table_cells(terminal.getvalue(), method)[5:10], method
            # the ceiling (the study holds oracle jobs): summary.md's second table, cell for cell
            shown = [td.text for td in driver.find_elements(By.CSS_SELECTOR, f'#summary-ceiling tr[data-method="{method}"] td[data-stat]')]
            assert shown == _table_cells(ceiling_md, method)[2:5], method
        headers = [th.text for th in driver.find_elements(By.CSS_SELECTOR, "#summary thead th")][2:]
        assert headers == _table_cells(markdown, "method")[3:8]  # the window in the headers: "adaptive return, last 10 %"
        headers = [th.text for th in driver.find_elements(By.CSS_SELECTOR, "#summary-ceiling thead th")][2:]
        assert headers == _table_cells(ceiling_md, "method")[2:5]
        for table in ("summary", "summary-ceiling"):  # neither table runs past the page at 1400 px
            assert driver.execute_script(f"return document.getElementById('{table}').getBoundingClientRect().right") <= 1400
        caption = driver.find_element(By.ID, "summary-caption").text
        assert "mean [95 % Student-t interval] (n seeds)" in caption and "last 10 %" in caption
        # the JavaScript copy of the rule, on values that stress it (exact ties, narrow intervals, percent)
        rng = random.Random(7)
        cases = []
        for _ in range(3000):
            scale = 10 ** rng.uniform(-5, 4)
            mean = round(rng.gauss(0, 1) * scale, rng.randint(0, 6)) if rng.random() < 0.4 else rng.gauss(0, 1) * scale
            half = 0.0 if rng.random() < 0.1 else abs(rng.gauss(0, 1)) * scale * 10 ** rng.uniform(-3, 1)
            stat = {"n": rng.randint(1, 5), "mean": mean, "ci_low": mean - half, "ci_high": mean + half}
            if rng.random() < 0.2:
                stat["ci_low"] = stat["ci_high"] = None
            cases.append([stat, rng.random() < 0.5])
        cases += [[{"n": 2, "mean": x, "ci_low": x - 0.05, "ci_high": x + 0.05}, p] for x in (0.125, 2.5, -2.5, 11.25, -0.0) for p in (0, 1)]
        js = driver.execute_script("return arguments[0].map(([s, p]) => summaryCell(s, p))", cases)
        assert js == [cell(s, bool(p)) for s, p in cases]

        # curves: 8 methods start smoothed (rolling mean of 5) and without bands; each one drawn and in the legend
        curves = driver.execute_script("""const c = document.getElementById('curves-plot');
            return {lines: c.data.filter(t => t.fill !== 'toself').map(t => [t.legendgroup, t.visible, t.y.filter(v => v !== null).length]),
                    bands: c.data.filter(t => t.fill === 'toself').length, smooth: document.getElementById('curve-smooth').value,
                    legend: [...c.querySelectorAll('.legend .traces')].map(e => e.textContent),
                    drawn: [...c.querySelectorAll('.scatterlayer .trace .js-line')].filter(p => (p.getAttribute('d') || '').length > 10).length}""")
        assert sorted(g for g, _, _ in curves["lines"]) == sorted(methods) and all(v is True and k > 0 for _, v, k in curves["lines"])
        assert curves["smooth"] == "5" and curves["bands"] == 0 and curves["drawn"] == 9, curves
        assert all(any(t.startswith(f"{m} (") for t in curves["legend"]) for m in methods if m != "oracle"), curves["legend"]
        assert any(t.startswith("oracle: the ceiling (") for t in curves["legend"]), curves["legend"]
        dash = driver.execute_script("""return document.getElementById('curves-plot').data
            .filter(t => t.legendgroup === 'oracle' && t.fill !== 'toself').map(t => t.line.dash)""")
        assert dash == ["dash"]  # the ceiling is drawn dashed, as in the figures
        _check_chart(driver, "curves-plot")
        # the legend switches a method off and on again
        visible = "return document.getElementById('curves-plot').data.filter(t => t.legendgroup === 'pets' && t.fill !== 'toself')[0].visible"
        toggle = next(e for e in driver.find_elements(By.CSS_SELECTOR, "#curves-plot .legend .traces")
                      if e.text.startswith("pets (")).find_element(By.CSS_SELECTOR, ".legendtoggle")
        toggle.click()
        wait.until(lambda d: d.execute_script(visible) == "legendonly")
        driver.execute_script("return new Promise(r => setTimeout(r, 700))")  # not a double-click
        toggle = next(e for e in driver.find_elements(By.CSS_SELECTOR, "#curves-plot .legend .traces")
                      if e.text.startswith("pets (")).find_element(By.CSS_SELECTOR, ".legendtoggle")
        toggle.click()
        wait.until(lambda d: d.execute_script(visible) is True)
        # no smoothing: the curve is the served mean again
        driver.find_element(By.CSS_SELECTOR, '#curve-smooth option[value="1"]').click()
        raw = httpx.get(f"{api}/experiments/{exp_id}/curves", params={"metric": "return", "phase": "adapt"}, timeout=60).json()
        served = {m["method"]: m["mean"] for m in raw["methods"]}["casrl"]
        wait.until(lambda d: d.execute_script(
            "return document.getElementById('curves-plot').data.filter(t => t.legendgroup === 'casrl' && t.fill !== 'toself')[0].y") == served)
        driver.find_element(By.CSS_SELECTOR, '#curve-smooth option[value="5"]').click()

        # the evaluation grid: one panel per method, titles apart (8 side by side overlapped)
        heat = _check_chart(driver, "heatmap-plot")
        titles = [t for t in heat if t["kind"] == "annotation"]
        assert sorted(t["text"] for t in titles) == sorted(methods)
        assert len(driver.find_elements(By.CSS_SELECTOR, "#heatmap-plot .hm")) == 9

        # model error: a log axis, every method named, every stored value a visible bar
        error = _check_chart(driver, "model-error-plot")
        me = driver.execute_script("""const e = document.getElementById('model-error-plot');
            return {types: Object.keys(e._fullLayout).filter(k => /^xaxis[0-9]*$/.test(k)).map(k => e._fullLayout[k].type),
                    values: e.data.flatMap(t => t.x).filter(v => v !== null).length,
                    bars: [...e.querySelectorAll('.barlayer .point path')].filter(p => p.getBoundingClientRect().width >= 2).length}""")
        assert me["types"] and set(me["types"]) == {"log"}, me
        assert me["values"] > 0 and me["bars"] == me["values"], me
        labels = {t["text"] for t in error if t["kind"] == "tick"}
        no_model = {"pcpo", "oracle"}  # PCPO is model-free; the oracle plans on the true dynamics
        assert {m if m not in no_model else f"{m} (no model)" for m in methods} <= labels, labels
        note = driver.find_element(By.ID, "model-error-note").text
        assert "No model, so no error:" in note and all(m in note for m in no_model), note

        height = driver.execute_script(
            "return Math.ceil(document.querySelector('main').getBoundingClientRect().bottom + window.outerHeight - window.innerHeight)")
        driver.set_window_size(1400, min(6000, int(height) + 16))
        driver.execute_script("document.activeElement.blur(); return new Promise(r => setTimeout(r, 500))")  # no focus ring
        for plot in ("curves-plot", "heatmap-plot", "model-error-plot"):
            _check_chart(driver, plot)  # at the final size too
        shot = tmp_path / "dashboard-study.png"
        driver.save_screenshot(str(shot))
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        keep = os.environ.get("CASRL_DASHBOARD_STUDY_SCREENSHOT")
        if keep:
            Path(keep).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shot, keep)
        errors = [e for e in driver.get_log("browser") if e["level"] == "SEVERE"]
        assert errors == [], errors
    finally:
        driver.quit()
