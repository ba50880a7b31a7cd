"""The clinician's web console (issue 11) end to end in headless Chromium (Debian's, by Playwright):
sign in; a subject with an invalid field shows the server's message; a scan streams frames and
is aborted from the keyboard with the focus inside the 3D view; the detected artery column is
marked; safety events are announced; the page signs out when idle; the questionnaire is submitted;
a replay is scrubbed (its 3D view follows); a blinded replay plays and is rated; results show;
the page recovers when the stream drops; axe-core finds no serious violation; the project's own
code raises no page or console error. Each screen is photographed (`make screenshots`: docs/console/)."""

from __future__ import annotations

import re
import time

import pytest
from axe_playwright_python.sync_playwright import Axe
from browser import Chromium, screenshot
from live_server import module_server, wait_terminal
from playwright.sync_api import Page, expect

server = module_server("--fault-injection")
TIMEOUT_MS = 60_000


@pytest.fixture(scope="module")
def chromium():
    browser = Chromium()
    yield browser
    browser.close()


@pytest.fixture(scope="module")
def recorded(server):
    """Six finished scans (scripted policy, a few seconds each), for the replays (more than a
    page of five) and the rating."""
    with server.client("clinician") as client:  # one after another: the queue is bounded
        body = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 3.0}}
        return [
            wait_terminal(client, client.post("/scans", json=body).raise_for_status().json()["id"]) for _ in range(6)
        ]


@pytest.fixture(autouse=True)
def no_errors_of_our_own(chromium, server):
    """After every test: no page error, no console error from the console's own files; its pages closed."""
    yield
    chromium.close_pages()
    assert chromium.problems.own(server.url) == []


def sign_in(page: Page, server, role: str) -> None:
    page.goto(f"{server.url}/console/")
    page.get_by_label("Access token").fill(server.tokens[role])
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#who")).to_contain_text(role)


def serious_violations(page: Page) -> list[str]:
    """axe-core's serious and critical violations on the page as it is now."""
    violations = Axe().run(page).response["violations"]
    return [
        f"{v['id']}: {v['help']} ({len(v['nodes'])} nodes)"
        for v in violations
        if v["impact"] in ("serious", "critical")
    ]


def test_sign_in_refuses_a_wrong_token_then_opens_the_scan_screen(chromium, server):
    page = chromium.page()
    page.goto(f"{server.url}/console/")
    expect(page.get_by_role("heading", name="Sign in")).to_be_visible()
    assert serious_violations(page) == []
    screenshot(page, "signin")
    page.get_by_label("Access token").fill("udp_not-a-token")
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#token-error")).not_to_be_empty()
    sign_in(page, server, "clinician")
    expect(page.get_by_role("heading", name="Scan", exact=True)).to_be_visible()
    expect(page.get_by_role("button", name="Abort scan")).to_be_visible()
    expect(page.locator("#policy")).to_have_value("ultradp-wide")  # the default policy
    page.close()


def test_the_page_signs_out_after_idle_time(chromium, server):
    page = chromium.page()
    page.goto(f"{server.url}/console/?idle_minutes=0.05")  # 3 s instead of 15 min
    page.get_by_label("Access token").fill(server.tokens["operator"])
    page.get_by_role("button", name="Sign in").click()
    expect(page.locator("#who")).to_contain_text("operator")
    expect(page.get_by_role("heading", name="Sign in")).to_be_visible(timeout=TIMEOUT_MS)
    expect(page.locator("#signin-note")).to_contain_text("signed out after")
    assert page.request.get(f"{server.url}/api/v1/session").status == 401  # the session itself is closed
    page.close()


def test_a_subject_with_an_invalid_field_shows_the_servers_message_inline(chromium, server):
    page = chromium.page()
    sign_in(page, server, "clinician")
    page.get_by_role("button", name="New subject").click()
    page.get_by_label("Subject id").fill("web-subject-1")
    page.get_by_label("Body-mass index (kg/m²)").fill("99")
    page.get_by_role("button", name="Create subject").click()
    bmi = page.get_by_label("Body-mass index (kg/m²)")
    expect(page.locator("#subject-bmi-error")).to_contain_text("bmi = 99 is out of range")
    expect(bmi).to_have_attribute("aria-invalid", "true")
    expect(bmi).to_be_focused()
    assert serious_violations(page) == []
    screenshot(page, "new-subject")
    with server.client("clinician") as client:  # the refused document created nothing
        assert client.get("/subjects/web-subject-1").status_code == 404
    bmi.fill("25")
    page.get_by_role("button", name="Create subject").click()
    expect(page.locator("#toast")).to_contain_text("web-subject-1 created")
    expect(page.locator("#subject")).to_have_value("web-subject-1")
    page.close()


SLOW_SWEEP = "scripted:speed_m_s=0.0005"  # a 100 s sweep, past the scan's 90 s limit (the shipped one ends after 33 s)


def offer_slow_sweep(page: Page) -> None:
    """List ``SLOW_SWEEP`` among the page's policies, for a test that must abort a scan still
    running: a live scan follows the wall clock, and on a loaded machine the test's own steps
    (frames, screenshots) outlast the shipped scripted sweep."""

    def add(route) -> None:
        response = route.fetch()
        listing = response.json()
        listing["items"].append({"name": SLOW_SWEEP, "kind": "scripted"})
        route.fulfill(response=response, json=listing)

    page.route("**/api/v1/policies", add)


def _frame_times(page: Page, count: int) -> list[str]:
    """Wait for ``count`` different ultrasound frames to be shown; their times. (Polled from
    here: the console's Content-Security-Policy rightly refuses Playwright's string functions.)"""
    seen: list[str] = []
    image = page.locator("#us-image")
    deadline = time.monotonic() + TIMEOUT_MS / 1000
    while len(seen) < count:
        assert time.monotonic() < deadline, f"only {len(seen)} frames shown"
        t = image.get_attribute("data-t")
        if t and (not seen or t != seen[-1]):
            seen.append(t)
        page.wait_for_timeout(100)
    return seen


def test_a_scan_streams_is_aborted_from_inside_the_3d_view_and_gets_its_questionnaire(chromium, server):
    page = chromium.page()
    offer_slow_sweep(page)
    sign_in(page, server, "clinician")
    page.locator("#policy").select_option(SLOW_SWEEP)
    view = page.locator("#view3d")
    page.frame_locator("#view3d").locator("canvas").first.wait_for(timeout=TIMEOUT_MS)  # loaded before the scan
    heartbeats = _record_heartbeats(page)
    page.get_by_role("button", name="Start scan").click()
    times = _frame_times(page, 3)
    assert len(set(times)) == 3  # the ultrasound frames change
    try:
        expect(page.locator("#live-state")).to_have_attribute("data-state", "running")
    except AssertionError as error:  # say what the page sent and what the server saw
        with server.client("clinician") as client:
            scans = client.get("/scans", params={"limit": 1}).json()["items"]
        raise AssertionError(f"{scans}; heartbeats (sent, answered: s from the click; status): {heartbeats}") from error
    screenshot(page, "scan")
    view.click()  # the focus goes into the 3D view's document
    assert page.evaluate("document.activeElement.id") == "view3d"
    page.keyboard.press("Escape")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "aborted", timeout=TIMEOUT_MS)
    expect(page.locator("#live-state")).to_contain_text("abort_request")
    assert serious_violations(page) == []  # the scan screen, checked once the scan has ended

    page.locator("#after-link").click()
    expect(page.get_by_role("heading", name="Comfort questionnaire")).to_be_visible()
    expect(page.locator('dd[data-metric="state"]')).to_have_text("aborted")
    page.get_by_role("button", name="Submit questionnaire").click()  # nothing answered: the server says what
    expect(page.locator("#q-comfort-error")).not_to_be_empty()
    for link, value in (("comfort", 4), ("perceived-safety", 5), ("efficiency", 3), ("pain", 1), ("acceptance", 5)):
        page.locator(f'input[name="{link}"][value="{value}"]').check()
    page.get_by_label("Anything else you would like to tell us?").fill("felt fine")
    assert serious_violations(page) == []
    screenshot(page, "after-scan")
    page.get_by_role("button", name="Submit questionnaire").click()
    expect(page.locator("#questionnaire-done")).to_contain_text("recorded")
    with server.client("clinician") as client:
        summary = client.get("/questionnaires/summary").json()["policies"][SLOW_SWEEP]
    assert summary["pain"] == {"mean": 1.0, "sd": 0.0, "n": 1}
    page.close()


def test_double_start_then_abort_retracts_the_running_scan_and_the_patient_is_named(chromium, server):
    """The double Start of issue 29: while the robot scans, Start and the form are locked (a
    second click starts nothing) and another client's scan queues; Esc aborts what the robot
    does (the running scan retracts, the queued one is cancelled), and the subject is named on
    the live, after-scan and replay screens."""
    page = chromium.page()
    offer_slow_sweep(page)
    sign_in(page, server, "clinician")
    page.locator("#policy").select_option(SLOW_SWEEP)
    page.get_by_role("button", name="Start scan").click()
    expect(page.locator("#live-state")).to_have_attribute("data-state", "running", timeout=TIMEOUT_MS)
    for control in ("#start", "#subject", "#policy"):
        expect(page.locator(control)).to_be_disabled()
    page.locator("#start").click(force=True)  # the second Start: a locked button submits nothing
    expect(page.locator("#live-identity")).to_contain_text("Subject default")
    expect(page.locator("#live-identity")).to_contain_text("scripted")
    with server.client("clinician") as client:
        running = client.get("/robot").json()["current_scan"]
        assert [s["id"] for s in client.get("/scans", params={"state": "queued"}).json()["items"]] == []
        body = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 3.0}}
        queued = client.post("/scans", json=body).raise_for_status().json()  # another client's, queued
        assert queued["state"] == "queued"
        expect(page.locator("#robot-state")).to_contain_text("1 scan(s) queued")
        page.keyboard.press("Escape")
        ended = wait_terminal(client, running)
        assert ended["state"] == "aborted" and ended["end_reason"] == "abort_request", ended
        assert ended["metrics"]["abort_latency_ms"] is not None  # the loop commanded the retract
        assert wait_terminal(client, queued["id"])["state"] == "aborted"
    expect(page.locator("#toast")).to_contain_text(f"Scan {running} aborted")
    expect(page.locator("#live-state")).to_have_attribute("data-state", "aborted", timeout=TIMEOUT_MS)
    expect(page.locator("#start")).to_be_enabled(timeout=TIMEOUT_MS)  # the robot is free again
    page.locator("#after-link").click()
    expect(page.locator("#after-identity")).to_contain_text("Subject default")
    page.goto(f"{server.url}/console/#/replays/{running}")
    expect(page.locator("#replay-identity")).to_contain_text("Subject default")
    expect(page.locator("#replay-identity")).to_contain_text("scripted")
    page.close()


def _record_heartbeats(page: Page) -> list[tuple[float, float | None, int | None]]:
    """The page's heartbeat requests from now on: (sent, answered (s from now), status)."""
    start, sent, log = time.monotonic(), {}, []
    page.on("request", lambda r: sent.setdefault(r, time.monotonic() - start) if r.url.endswith("/heartbeat") else None)

    def answered(response) -> None:
        if response.url.endswith("/heartbeat"):
            at = round(time.monotonic() - start, 2)
            log.append((round(sent.get(response.request, -1.0), 2), at, response.status))

    page.on("response", answered)
    page.on(
        "requestfailed",
        lambda r: log.append((round(sent.get(r, -1.0), 2), None, None)) if r.url.endswith("/heartbeat") else None,
    )
    return log


RED_MARKER_PIXELS = """() => {
    const canvas = document.getElementById("us-marker");
    const pixels = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
    let red = 0;
    for (let i = 0; i < pixels.length; i += 4) if (pixels[i] > 200 && pixels[i + 1] < 60 && pixels[i + 3] > 0) red++;
    return red;
}"""


def test_the_page_marks_the_detected_column_and_recovers_when_the_stream_drops(chromium, server):
    page = chromium.page()
    sockets = []

    def route(socket) -> None:
        socket.connect_to_server()  # forwarded both ways as it is
        sockets.append(socket)

    page.route_web_socket(re.compile(r".*/api/v1/telemetry.*"), route)
    sign_in(page, server, "operator")
    with server.client("clinician") as client:  # the VS baseline reports the artery column it detects
        scan = client.post(
            "/scans", json={"subject": "default", "policy": "vs", "options": {"max_duration_s": 40.0}}
        ).json()
        _frame_times(page, 2)
        deadline = time.monotonic() + TIMEOUT_MS / 1000
        while page.evaluate(RED_MARKER_PIXELS) == 0:  # the detected column, drawn over the image
            assert time.monotonic() < deadline, "no artery column marked"
            page.wait_for_timeout(200)
        sockets[-1].close()  # the stream drops
        expect(page.locator("#stale")).to_be_visible()
        expect(page.locator("#stale")).to_contain_text("Reconnecting")
        before = page.locator("#us-image").get_attribute("data-t")
        deadline = time.monotonic() + TIMEOUT_MS / 1000
        while page.locator("#us-image").get_attribute("data-t") == before:  # frames again, by themselves
            status = client.get(f"/scans/{scan['id']}").json()
            assert status["state"] == "running", f"the scan ended before the page reconnected: {status}"
            assert time.monotonic() < deadline, f"no frame after t = {before} s; {len(sockets)} sockets"
            page.wait_for_timeout(200)
        expect(page.locator("#stale")).to_be_hidden()
        assert len(sockets) >= 2  # it reconnected by itself
        client.post(f"/scans/{scan['id']}/abort")
        wait_terminal(client, scan["id"])
    expect(page.locator("#live-state")).to_have_attribute("data-state", "aborted", timeout=TIMEOUT_MS)
    page.close()


RECORD_ANNOUNCEMENTS = """() => {
    window.announced = [];
    const region = document.getElementById("safety-announcer");
    new MutationObserver(() => window.announced.push(region.textContent))
        .observe(region, { childList: true, characterData: true, subtree: true });
}"""


def test_safety_events_are_listed_and_announced_to_screen_readers(chromium, server):
    page = chromium.page()
    sign_in(page, server, "operator")
    expect(page.locator("#safety-announcer")).to_have_attribute("aria-live", "assertive")
    page.evaluate(RECORD_ANNOUNCEMENTS)  # a newer event may replace an announcement before a poll sees it
    with server.client("clinician") as client:
        scan = client.post(
            "/scans",
            json={
                "subject": "default",
                "policy": "scripted",
                "options": {"max_duration_s": 30.0, "faults": {"at_s": 2.0, "sensor": "wrench_nan"}},
            },
        ).json()
        expect(page.locator("#events li", has_text="sensor_fault").first).to_be_visible(timeout=TIMEOUT_MS)
        wait_terminal(client, scan["id"])
    # The fault holds first (listed as a hold, summed up politely), then retracts (announced at once).
    expect(page.locator('#events li[data-severity="caution"]', has_text="sensor_fault").first).to_be_visible()
    expect(page.locator('#events li[data-severity="serious"]', has_text="sensor_fault").first).to_be_visible()
    announced = page.evaluate("() => window.announced")
    assert any("sensor_fault" in text for text in announced) and all("retract" in text for text in announced if text)
    expect(page.locator("#safety-status")).to_contain_text("safety hold(s)", timeout=TIMEOUT_MS)
    page.close()


def test_a_replay_scrubs_images_traces_and_the_3d_view_together_and_its_cine_plays(chromium, server, recorded):
    page = chromium.page()
    sign_in(page, server, "operator")
    page.get_by_role("link", name="Replays").click()
    page.locator("#filter-policy").select_option("scripted")
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#replay-table")).to_have_attribute("data-query", re.compile(r"policy=scripted"))
    rows = page.locator("#replay-table tbody tr")
    expect(rows.first).to_be_visible()
    policies = [row.locator("td").all_inner_texts()[2] for row in rows.all()]
    assert set(policies) == {"scripted"}, policies
    assert serious_violations(page) == []
    screenshot(page, "replays")
    page.locator("#filter-page-size").select_option("5")
    page.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#replay-table")).to_have_attribute("data-query", re.compile(r"limit=5"))
    expect(rows).to_have_count(5)
    first_page = [row.inner_text() for row in rows.all()]
    page.get_by_role("button", name="Next page").click()
    expect(page.locator("#replays-page")).to_have_text("Page 2")
    assert rows.count() >= 1 and not {row.inner_text() for row in rows.all()} & set(first_page)
    page.get_by_role("button", name="First page").click()
    expect(page.locator("#replays-page")).to_have_text("Page 1")
    assert rows.first.inner_text() == first_page[0]
    scan = recorded[0]
    page.goto(f"{server.url}/console/#/replays/{scan['id']}")
    expect(page.get_by_role("heading", name=re.compile("Replay of scan"))).to_be_visible()
    slider = page.get_by_label("Timeline")
    frames = int(slider.get_attribute("max")) + 1
    assert frames >= 30
    view = page.locator("#replay-view3d")
    expect(view).to_have_attribute("src", re.compile("/api/v1/view/replay/"))
    slider.focus()
    page.keyboard.press("End")
    us = page.locator("#replay-us")
    expect(us).to_have_attribute("data-index", str(frames - 1))
    expect(us).to_have_attribute("src", re.compile(rf"/replay/frames/{frames - 1}\?image=ultrasound"))
    expect(page.locator("#replay-camera")).to_have_attribute("src", re.compile(rf"frames/{frames - 1}\?image=camera"))
    end_time = page.locator("#replay-time").inner_text()
    expect(view).to_have_attribute("data-t", re.compile(r"^\d"))  # the 3D view was moved to that time
    # the embedded view is a replay scene of its own: Viser shows its timeline slider
    expect(page.frame_locator("#replay-view3d").get_by_text("Timeline (s)")).to_be_visible(timeout=TIMEOUT_MS)
    for _ in range(10):
        page.keyboard.press("ArrowLeft")
    expect(us).to_have_attribute("data-index", str(frames - 11))
    assert page.locator("#replay-time").inner_text() != end_time
    expect(page.locator("#replay-us")).to_have_js_property("complete", True)
    assert page.evaluate("document.getElementById('replay-us').naturalWidth") == 128
    assert serious_violations(page) == []
    screenshot(page, "replay")
    played = _play(page, f"/api/v1/scans/{scan['id']}/video")
    assert played["width"] == 128 and played["time"] > 0.2
    assert played["duration"] == pytest.approx(frames / 10, abs=0.15)
    page.close()


def _play(page: Page, src: str) -> dict:
    """Play ``src`` in a <video> of the page for 0.8 s: its size, duration and the time reached."""
    return page.evaluate(
        """async (src) => {
        const video = Object.assign(document.createElement("video"), { muted: true, src });
        document.body.append(video);
        await video.play();
        await new Promise((done) => setTimeout(done, 800));
        const out = { width: video.videoWidth, height: video.videoHeight, duration: video.duration,
                      time: video.currentTime, codec: video.canPlayType('video/mp4; codecs="avc1.42E01E"') };
        video.remove();
        return out;
    }""",
        src,
    )


def test_a_rater_rates_blinded_replays_and_sees_the_policies_when_the_session_closes(chromium, server, recorded):
    page = chromium.page()
    sign_in(page, server, "rater")
    expect(page.get_by_role("heading", name="Blinded rating")).to_be_visible()
    page.get_by_label("Replays in the session").fill("2")
    assert serious_violations(page) == []
    screenshot(page, "ratings")
    page.get_by_role("button", name="New session").click()
    items = page.locator(".rating-item")
    expect(items).to_have_count(2)
    assert "scripted" not in page.content() and all(s["id"] not in page.content() for s in recorded)
    for k, item in enumerate(items.all()):
        video = item.locator("video")
        played = _play(page, video.get_attribute("src"))
        assert played["width"] == 128 and played["time"] > 0.2 and played["codec"] == "probably"
        item.get_by_label("Score (0 worst … 10 best)").fill(str(6 + k))
        item.get_by_role("button", name="Save score").click()
        expect(page.locator("#rating-progress")).to_contain_text(f"{k + 1} of 2 scored")
    assert serious_violations(page) == []
    screenshot(page, "rating-session")
    page.get_by_role("button", name="Close the session and reveal the policies").click()
    expect(page.locator(".revealed")).to_have_count(2)
    with server.client("clinician") as client:  # each replay revealed as the scan it was
        for text in page.locator(".revealed").all_inner_texts():
            policy, scan_id = re.fullmatch(r"Policy: (\S+); scan (\S+)", text).groups()
            assert client.get(f"/scans/{scan_id}").json()["policy"] == policy
    page.close()


def test_results_show_per_policy_summaries_with_plots_on_a_laptop_and_a_tablet(chromium, server, recorded):
    for name, viewport in (("results", (1366, 900)), ("results-tablet", (820, 1180))):
        page = chromium.page(viewport)
        sign_in(page, server, "clinician")
        page.get_by_role("link", name="Results").click()
        row = page.locator("#results-table tbody tr").filter(
            has=page.get_by_role("rowheader", name="scripted", exact=True)
        )
        expect(row).to_be_visible()
        expect(page.locator("#questionnaire-plot")).to_have_js_property("complete", True)
        assert page.evaluate("document.getElementById('questionnaire-plot').naturalWidth") > 100
        assert page.evaluate("document.documentElement.scrollWidth <= window.innerWidth")  # no sideways scrolling
        assert serious_violations(page) == []
        screenshot(page, name)
        page.close()
    tablet = chromium.page((820, 1180))
    sign_in(tablet, server, "clinician")
    expect(tablet.get_by_role("button", name="Abort scan")).to_be_in_viewport()
    assert tablet.evaluate("document.documentElement.scrollWidth <= window.innerWidth")
    screenshot(tablet, "scan-tablet")
    tablet.close()
