"""The incident report in the browser (issue 29, item 2): a real evaluation of the constant driver
writes a strip of the frames before each incident and ``report/index.html``; the page, opened in
a real headless Chromium (through Playwright), loads without console errors, its strips decode,
its incident counts are ``metrics.json``'s and its cause and location filters work. The strips
change no metric; a resumed evaluation whose older rollouts have no strips still makes the page
("no frames recorded"); ``--overwrite`` deletes the strips of the rollouts it deletes. The
browser test skips, saying why, without Chromium or Playwright."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from ocdrive_agents.drivers import camera_size, load_agent
from ocdrive_agents.evaluation import incidents as I
from ocdrive_agents.evaluation.protocol import Protocol, run_rollout
from ocdrive_agents.evaluation.rollout import main as rollout_main
from ocdrive_agents.names import INCIDENT_CAUSES

pytestmark = pytest.mark.usefixtures("one_thread")
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--model", "straight-fast", "--env", "OCDrive-Urban-v0", "--locations", "urban/test-0,urban/test-1",
        "--rollouts", "1", "--minutes", "0.5", "--workers", "2", "-q"]


@pytest.fixture(scope="module")
def evaluation(tmp_path_factory):
    """An evaluation of straight-fast on two town locations (it has incidents within seconds)."""
    out = tmp_path_factory.mktemp("incident-report") / "ev"
    assert rollout_main(ARGS + ["--out", str(out)]) == 0
    return out


def _incidents(out: Path) -> list[tuple[str, dict, int]]:
    doc = json.loads((out / "metrics.json").read_text())
    return [(r["location"], inc, r["rollout"]) for r in doc["rollouts"] for inc in r["incidents"]]


def test_every_incident_has_its_strip_and_context(evaluation):
    doc = json.loads((evaluation / "metrics.json").read_text())
    found = _incidents(evaluation)
    assert found, "straight-fast should have incidents in 30 s"
    assert len(found) == sum(doc["overall"]["interventions_by_cause"].values())
    for r in doc["rollouts"]:
        entries = I.read_incidents(evaluation, r)
        assert entries is not None and len(entries) == len(r["incidents"])
        for i, e in enumerate(entries):
            strip = evaluation / "incidents" / e["strip"]
            assert strip == I.strip_file(evaluation, r["location"], r["rollout"], i)
            assert strip.read_bytes()[:3] == b"\xff\xd8\xff"                     # a JPEG
            assert 5_000 < strip.stat().st_size < 200_000
            assert e["context"] and e["command"] in ("follow", "left", "straight", "right")
            assert len(e["frames"]) == I.STRIP_TILES and e["frames"][-1]["dt_s"] == 0.0
            assert e["frames"][0]["dt_s"] == pytest.approx(-I.STRIP_SECONDS)
            assert all(f["action"] == "straight-fast" for f in e["frames"] if not f["intervened"])
    page = evaluation / "report" / "index.html"
    text = page.read_text()
    assert "http://" not in text and "https://" not in text                   # nothing from the network
    size = sum(f.stat().st_size for f in (evaluation / "report").rglob("*") if f.is_file())
    assert size < 3_000_000, size


def test_strips_change_no_metric(tmp_path):
    """The same rollout with and without the recorder: the same record (a learned policy with a
    selector, so its weights are read too)."""
    agent = load_agent("sparse", None, "urban")
    p = Protocol(rollouts=1, minutes=0.3)
    made = []

    def hooks(env, log):
        made.append(I.IncidentRecorder(env, agent, log, 7, tmp_path, "urban/test-3", 0))
        return made

    plain = run_rollout(agent, "urban", "test-3", "gt", 7, p, image_size=camera_size(agent))
    with_strips = run_rollout(agent, "urban", "test-3", "gt", 7, p, image_size=camera_size(agent), hooks=hooks)
    assert plain == with_strips and not plain["incidents"]
    rec = made[0]
    assert len(rec.frames) == I.frames_of(I.STRIP_SECONDS) + 1
    last = rec.frames[-1]
    assert last["weights"] is not None and last["kept"].sum() == agent.model.config.k
    assert 0 <= last["expert"] < 9 and last["action"] is not None


def test_draw_strip_of_a_selector_frame():
    rng = np.random.default_rng(0)
    frame = {"image": rng.integers(0, 255, (96, 160, 3), dtype=np.uint8),
             "boxes": np.array([[10, 10, 40, 40], [60, 20, 90, 60], [0, 0, 0, 0]], np.float32),
             "box_mask": np.array([1, 1, 0], np.float32), "weights": np.array([0.7, 0.3, 0.0]),
             "kept": np.array([True, False, False]), "action": 3, "speed": 4.0, "intervened": False,
             "expert": 4, "dt_s": -0.75}
    strip = I.draw_strip([frame, {**frame, "dt_s": 0.0}], {k: frame[k] for k in ("image", "boxes", "box_mask")})
    tile_w = 160 * I.STRIP_SCALE
    assert strip.dtype == np.uint8 and strip.shape[1] == 3 * tile_w + 2 * 4
    assert I.encode_jpeg(strip)[:3] == b"\xff\xd8\xff"
    assert I._top(frame["weights"], frame["kept"]) == [0.7]


def test_classify_has_one_home():
    from experiments import diagnose

    assert diagnose.classify is I.classify and diagnose.Frame is I.Frame


def test_resumed_evaluation_without_older_strips_still_has_its_page(evaluation, tmp_path, capsys):
    """Rollouts driven by an older version have no strips: running the evaluation again drives
    nothing, and the page says "no frames recorded" for their incidents."""
    out = tmp_path / "ev"
    shutil.copytree(evaluation, out)
    shutil.rmtree(out / "report")
    for f in I.rollout_files(out, "urban_test-0_r0"):
        f.unlink()
    records = sorted((out / "rollouts").glob("*.json"))
    before = [f.stat().st_mtime_ns for f in records]
    assert rollout_main(ARGS + ["--out", str(out)]) == 0
    assert [f.stat().st_mtime_ns for f in records] == before                   # nothing driven again
    assert "incident report:" in capsys.readouterr().out
    text = (out / "report" / "index.html").read_text()
    old = [inc for loc, inc, _ in _incidents(out) if loc == "urban/test-0"]
    assert old and text.count("no frames recorded") == len(old)
    assert text.count("<article class='incident") == len(_incidents(out))


def test_damaged_or_foreign_incident_files_read_as_none(evaluation, tmp_path):
    out = tmp_path / "ev"
    shutil.copytree(evaluation, out)
    rec = json.loads((out / "rollouts" / "urban_test-0_r0.json").read_text())
    path = I.incidents_file(out, "urban/test-0", 0)
    assert I.read_incidents(out, rec) is not None
    for junk in ("[1, 2]", "{not json", json.dumps({**json.loads(path.read_text()), "seed": -1})):
        path.write_text(junk)
        assert I.read_incidents(out, rec) is None


def test_overwrite_deletes_the_strips_of_the_rollouts_it_deletes(evaluation, tmp_path):
    out = tmp_path / "ev"
    shutil.copytree(evaluation, out)
    assert list((out / "incidents").glob("urban_test-0_r0*"))
    assert rollout_main(["--expert", "--env", "OCDrive-Urban-v0", "--locations", "urban/test-1", "--rollouts", "1",
                         "--minutes", "0.1", "--workers", "1", "-q", "--no-report", "--overwrite",
                         "--out", str(out)]) == 0
    assert not list((out / "incidents").glob("urban_test-0_r0*"))
    assert not list((out / "incidents").glob("urban_test-1_r0_*.jpg"))   # the expert's rollout: --no-report


# ------------------------------------------------------------------------------ in the browser
def _browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"no Chromium at {CHROMIUM} (apt-get install chromium); the page is not opened in a browser")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("Playwright is not installed (pip install playwright; its browser download is not needed)")
    return sync_playwright


def test_the_page_in_a_headless_browser(evaluation):
    sync_playwright = _browser()
    doc = json.loads((evaluation / "metrics.json").read_text())
    by_cause = doc["overall"]["interventions_by_cause"]
    total = sum(by_cause.values())
    page_file = evaluation / "report" / "index.html"
    errors: list[str] = []
    requests: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
            "--disable-sync", "--no-first-run"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.on("console", lambda m: errors.append(m.text) if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda exc: errors.append(str(exc)))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(page_file.as_uri(), wait_until="load")
            assert errors == []
            assert all(u.startswith("file://") for u in requests), requests
            images = page.eval_on_selector_all("img", "els => els.map(e => [e.getAttribute('src'), e.complete, "
                                                      "e.naturalWidth])")
            strips = [i for i in images if i[0].startswith("incidents/")]
            assert len(strips) == total and any(i[0].startswith("fig7_map_") for i in images)
            assert all(done and width > 0 for _, done, width in images), images
            visible = "() => document.querySelectorAll('.incident:not([hidden])').length"
            assert page.evaluate(visible) == total == int(page.inner_text("#shown"))
            overall = page.eval_on_selector_all("#metrics tr[data-scope='overall'] td[data-cause]",
                                                "els => els.map(e => [e.dataset.cause, Number(e.textContent)])")
            assert dict(overall) == by_cause
            for cause in INCIDENT_CAUSES:
                page.click(f"button[data-cause='{cause}']")
                assert page.evaluate(visible) == by_cause[cause] == int(page.inner_text("#shown"))
                causes = page.eval_on_selector_all(".incident:not([hidden])", "els => els.map(e => e.dataset.cause)")
                assert set(causes) <= {cause}
            page.click("button[data-cause='all']")
            assert page.evaluate(visible) == total
            for loc, m in doc["per_location"].items():
                page.select_option("#f-location", loc)
                assert page.evaluate(visible) == sum(m["interventions_by_cause"].values())
                shown = page.eval_on_selector_all("section.location:not([hidden])", "els => els.map(e => e.dataset.location)")
                assert shown == [loc]
            assert errors == []
        finally:
            browser.close()
