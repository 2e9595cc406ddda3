"""The dashboard in a real headless Chromium, and ``casrl report``, on a finished smoke experiment.

The experiment is real: submitted over HTTP to a uvicorn server and run by a real
``casrl worker --burst`` (casrl and PETS, 2 seeds, a 2x2 evaluation grid).  The browser
is Debian's ``chromium`` driven by Selenium through the system ``chromedriver``; the
network is closed, so plotly.js must come from the service itself.

Set ``CASRL_DASHBOARD_SCREENSHOT=docs/img/dashboard.png`` to keep the screenshot.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import redis
import uvicorn

from casrl.registry import available_envs, available_methods
from service.api.app import create_app
from service.core.settings import Settings
from service.core import db as dbmod
from service.core.db import migrate
from service.results.palette import color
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
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning",
                                        timeout_graceful_shutdown=1))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    wait_until(lambda: srv.started, timeout=20, what="uvicorn")
    api = f"http://127.0.0.1:{port}"
    try:
        exp = httpx.post(f"{api}/experiments", json=SPEC, timeout=60).json()
        worker = start_worker(settings, "--burst")
        assert worker.wait(timeout=150) == 0, stop_process(worker)
        stop_process(worker)
        status = httpx.get(f"{api}/experiments/{exp['id']}").json()["progress"]
        assert status["status"] == "finished", status
        yield api, exp["id"], settings
    finally:
        srv.should_exit = True
        thread.join(timeout=10)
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
