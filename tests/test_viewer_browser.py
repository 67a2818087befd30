"""The map viewer (/ui) end to end in a real browser: Debian's Chromium driven by Playwright against a real
server on a loopback port with auth on, a map of two sessions (two robots) and recorded loop closures.

Chromium is the system's (``/usr/bin/chromium``, Debian's ``chromium`` package); when it is missing and the
test runs as root, the ``chromium`` fixture installs it with apt-get (within ``APT_TIMEOUT_S``), else the
test skips and says why. Playwright never downloads a browser of its own here (no ``playwright install``).

Set ``VIEWER_SCREENSHOT=docs/ui.png`` to keep the checked screenshot (the README's figure).
"""

from __future__ import annotations

import io
import math
import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from typer.testing import CliRunner

from service.cli import app as cli
from service.client import Client
from service.process import ServiceProcess
from tests.service_util import TINY_GEOMETRY, TINY_SPEC, make_checkpoint, pose_at, synthetic_scan

pytestmark = pytest.mark.e2e

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
APT_TIMEOUT_S = 900
VIEWPORT = {"width": 1280, "height": 800}
SCREENSHOT_ENV = "VIEWER_SCREENSHOT"
FIRST_LOOP = 16  # places of the first session, on a circle
RADIUS_M = 40.0
REVISITS = 8  # places of the first session the second one drives past again (loop closures)
NEW_PLACES = 5  # places only the second session sees
DRIFT_M = 2.0  # the second session's odometry drift per keyframe, so its closures show as lines
QUERY_PLACE = 5
CLOSURE_RGB = (0xD8, 0x1B, 0x60)  # --closure in viewer.css
SESSION_RGB = ((0x1F, 0x77, 0xB4), (0xFF, 0x7F, 0x0E))  # the palette's first two colours in viewer.js


def _apt_get(args: list[str], deadline: float) -> subprocess.CompletedProcess[str] | None:
    left = deadline - time.monotonic()
    if left <= 0:
        return None
    try:
        return subprocess.run(["apt-get", *args], capture_output=True, text=True, timeout=left,
                              env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"}, check=False)
    except subprocess.TimeoutExpired:
        return None


def _install_chromium() -> str | None:
    """apt-get install chromium (after an apt-get update if the first try fails); None or why not."""
    if os.geteuid() != 0:
        return f"{CHROMIUM} is missing and this is not root (run: apt-get install -y chromium)"
    if shutil.which("apt-get") is None:
        return f"{CHROMIUM} is missing and there is no apt-get to install Debian's chromium"
    deadline = time.monotonic() + APT_TIMEOUT_S
    done = _apt_get(["install", "-y", "chromium"], deadline)
    if done is None or done.returncode != 0:
        _apt_get(["update"], deadline)
        done = _apt_get(["install", "-y", "chromium"], deadline)
    if done is None:
        return f"apt-get install chromium did not finish within {APT_TIMEOUT_S} s"
    if done.returncode != 0 or not CHROMIUM.exists():
        return f"apt-get install chromium failed ({done.returncode}): {(done.stderr or done.stdout)[-400:]}"
    return None


@pytest.fixture(scope="session")
def chromium() -> Path:
    pytest.importorskip("playwright.sync_api", reason="Playwright is not installed (pip install -e '.[ui]')")
    if not CHROMIUM.exists():
        why = _install_chromium()
        if why is not None:
            pytest.skip(why)
    return CHROMIUM


def _second_session_pose(j: int) -> dict:
    """Where the second session's odometry puts its j-th keyframe: the first loop's place j, drifted."""
    a = 2 * math.pi * j / FIRST_LOOP
    drift = DRIFT_M * (j + 1)
    return pose_at(RADIUS_M * math.cos(a) + drift, RADIUS_M * math.sin(a) + drift, math.degrees(a) + 90)


@pytest.fixture(scope="module")
def viewer_map(tmp_path_factory):
    """(server, read key, {place: [keyframe ids]}, closures): a live server with auth on and one map."""
    root = tmp_path_factory.mktemp("viewer")
    model = make_checkpoint(root / "tiny.pt")
    made = CliRunner().invoke(cli, ["create-key", "--role", "admin", "--name", "root",
                                    "--data-dir", str(root / "data")])
    assert made.exit_code == 0, made.output
    admin = made.output.strip()
    with ServiceProcess(root / "data", model, auth=True) as svc, Client(svc.url, api_key=admin) as c:
        read_key = c.create_api_key("viewer", "read")
        c.create_map("depot", geometry=TINY_GEOMETRY, description="two robots, one loop")
        places: dict[int, list[int]] = {}
        for i in range(FIRST_LOOP):
            a = 2 * math.pi * i / FIRST_LOOP
            kf = c.add_keyframe("depot", pose_at(RADIUS_M * math.cos(a), RADIUS_M * math.sin(a),
                                                 math.degrees(a) + 90), synthetic_scan(i),
                                timestamp=float(i), robot_id="r1", session_id="day1")
            places[i] = [kf.id]
        for j in range(REVISITS):  # loop-closure mode: the same places again, so each is an accepted hit
            out = c.localize("depot", _second_session_pose(j), synthetic_scan(j), timestamp=100.0 + j,
                             robot_id="r2", session_id="day2")
            assert out.closures, f"revisit of place {j} recorded no closure"
            places[j].append(out.keyframe.id)
        for n in range(NEW_PLACES):  # then somewhere new: no closures
            x = RADIUS_M + DRIFT_M * REVISITS + 12.0 * (n + 1)
            out = c.localize("depot", pose_at(x, -RADIUS_M / 2), synthetic_scan(1000 + n),
                             timestamp=200.0 + n, robot_id="r2", session_id="day2")
            assert out.closures == []
            places[1000 + n] = [out.keyframe.id]
        closures = list(c.list_closures("depot"))
        yield svc, read_key, places, closures


def test_viewer_shows_the_map_closures_range_image_and_query_hits(chromium, viewer_map, tmp_path):
    from playwright.sync_api import sync_playwright

    svc, read_key, places, closures = viewer_map
    keyframes = sum(len(ids) for ids in places.values())
    assert len(closures) >= REVISITS
    scan_path = tmp_path / "query.bin"
    scan_path.write_bytes(np.ascontiguousarray(synthetic_scan(QUERY_PLACE), dtype="<f4").tobytes())
    problems: list[str] = []

    with sync_playwright() as pw:
        context = pw.chromium.launch_persistent_context(
            str(tmp_path / "profile"), executable_path=str(chromium), headless=True, args=CHROMIUM_ARGS,
            viewport=VIEWPORT)
        try:
            page = context.new_page()
            page.on("pageerror", lambda exc: problems.append(f"page error: {exc}"))
            page.on("console", lambda m: m.type == "error" and problems.append(f"console: {m.text}"))

            # the page loads without a key; its first API call is refused and says so
            page.goto(f"{svc.url}/ui/")
            page.wait_for_selector("#status[data-kind=error]")
            assert "missing_api_key" in page.text_content("#status")

            page.fill("#api-key", read_key)
            page.click("#use-key")
            page.wait_for_selector(".map-button[data-map=depot]")
            # entered once: a reload keeps it (sessionStorage) and lists the maps straight away
            page.reload()
            page.wait_for_selector(".map-button[data-map=depot]")
            assert page.input_value("#api-key") == read_key

            page.click(".map-button[data-map=depot]")
            page.wait_for_selector("body[data-state=map]")
            svg = page.locator("#trajectory")
            assert svg.get_attribute("data-keyframes") == str(keyframes)
            assert page.locator("circle.keyframe").count() == keyframes
            assert svg.get_attribute("data-closures") == str(len(closures))
            assert page.locator("line.closure").count() == len(closures)
            assert page.locator("polyline.path").count() == 2  # one per session
            legend = page.locator("#legend .legend-item").all_text_contents()
            assert legend == ["day1", "day2", "loop closure"]
            assert re.fullmatch(r"grid \d+ m", page.text_content("#grid-label"))
            page.select_option("#colour-by", "robot_id")
            assert page.locator("#legend .legend-item").all_text_contents() == ["r1", "r2", "loop closure"]
            page.select_option("#colour-by", "session_id")
            # colours by session: the two sessions' keyframes differ, each session's agree
            fills = {s: {page.get_attribute(f'circle.keyframe[data-id="{i}"]', "fill") for i in ids}
                     for s, ids in (("day1", [p[0] for k, p in places.items() if k < 1000]),
                                    ("day2", [p[-1] for k, p in places.items() if k >= 1000 or len(p) > 1]))}
            assert len(fills["day1"]) == len(fills["day2"]) == 1 and fills["day1"] != fills["day2"]
            # each closure's line joins its two keyframes' marks
            first = closures[0]
            line = page.locator(f'line.closure[data-id="{first["id"]}"]')
            for end, kid in (("1", first["keyframe_id"]), ("2", first["matched_keyframe_id"])):
                mark = page.locator(f'circle.keyframe[data-id="{kid}"]')
                assert float(line.get_attribute(f"x{end}")) == pytest.approx(float(mark.get_attribute("cx")))
                assert float(line.get_attribute(f"y{end}")) == pytest.approx(float(mark.get_attribute("cy")))

            # scroll zooms in about the pointer, double-click fits the map again
            fitted = [float(v) for v in svg.get_attribute("viewBox").split()]
            box = svg.bounding_box()
            page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
            page.mouse.wheel(0, -300)
            page.wait_for_function("w => document.getElementById('trajectory').viewBox.baseVal.width < w",
                                   arg=fitted[2])
            page.dblclick("#trajectory", position={"x": 5, "y": 5})
            assert [float(v) for v in svg.get_attribute("viewBox").split()] == pytest.approx(fitted)

            # a keyframe's range image on click, as the map stores it (16 x 64 for the tiny sensor)
            picked = places[3][0]
            assert not page.is_visible("#range-image")  # nothing until a keyframe is picked
            page.click(f'circle.keyframe[data-id="{picked}"]')
            page.wait_for_selector(f'#range-image[data-keyframe="{picked}"]')
            size = page.evaluate("() => { const i = document.getElementById('range-image');"
                                 " return [i.naturalWidth, i.naturalHeight]; }")
            assert size == [TINY_SPEC.width, TINY_SPEC.beams]
            assert f"{TINY_SPEC.width} x {TINY_SPEC.beams}" in page.text_content("#range-caption")
            assert page.locator("#keyframe-details dd").first.text_content() == str(picked)

            # a query from a scan file: its hits drawn, the place's keyframes accepted, the query placed
            page.set_input_files("#query-file", str(scan_path))
            page.click("#run-query")
            page.wait_for_selector("circle.hit")
            assert int(svg.get_attribute("data-hits")) == page.locator("circle.hit").count() > 0
            accepted = {int(i) for i in page.locator("circle.hit.accepted").evaluate_all(
                "els => els.map(e => e.dataset.id)")}
            assert accepted and accepted <= set(places[QUERY_PLACE])
            assert page.locator("path.query-mark").count() == 1
            assert page.locator("#hit-list li").count() == page.locator("circle.hit").count()

            shot = page.screenshot()
        finally:
            context.close()

    image = np.asarray(Image.open(io.BytesIO(shot)).convert("RGB"))
    assert image.shape == (VIEWPORT["height"], VIEWPORT["width"], 3)
    assert len(np.unique(image.reshape(-1, 3), axis=0)) > 50 and image.std() > 10  # not blank

    def pixels_near(rgb: tuple[int, int, int]) -> int:
        return int((np.abs(image.astype(int) - rgb).max(axis=2) < 40).sum())

    assert pixels_near(CLOSURE_RGB) > 50  # the dashed closure lines are on screen
    assert all(pixels_near(rgb) > 50 for rgb in SESSION_RGB)  # both sessions' marks and paths
    # nothing broke in the page: no script error, no refused resource but the deliberate keyless call
    assert [p for p in problems if "401" not in p] == []
    if os.environ.get(SCREENSHOT_ENV):
        Path(os.environ[SCREENSHOT_ENV]).write_bytes(shot)
