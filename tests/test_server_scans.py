"""The console's scan lifecycle against a live uvicorn (docs/api.md): start, follow, abort, robot
stop, idempotency, SIGTERM and SIGKILL, safety settings, bad input."""

from __future__ import annotations

import hashlib
import json
import random
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path

import httpx
import numpy as np
import pytest
import sqlalchemy
from live_server import ROOT, LiveServer, module_server, telemetry, wait_for, wait_terminal

from server.schemas import ScanCreate
from ultradp.control.safety import SafetyLimits
from ultradp.data.episode import Episode
from ultradp.documents import file_sha256
from ultradp.policies.registry import checkpoint_path
from ultradp.policies.scripted import ScriptedPolicy
from ultradp.scan import WallClockPacer, run_scan
from ultradp.sim.env import EnvConfig, EnvState
from ultradp.sim.subject import load_subject

EXPERT = {"subject": "default", "policy": "expert"}


server = module_server("--unpaced", "--fault-injection")


@pytest.fixture
def clinician(server):
    with server.client("clinician") as client:
        yield client


def start(client, body=EXPERT, **headers):
    response = client.post("/scans", json=body, headers=headers)
    assert response.status_code == 202, response.text
    return response


def scanning(scan) -> bool:
    """The probe is on the neck and moving along it."""
    return scan["state"] == "running" and scan["metrics"].get("in_contact") and scan["progress"] > 0.1


def test_full_lifecycle_with_the_expert(server, clinician):
    response = start(clinician)
    scan = response.json()
    assert scan["state"] == "queued"
    assert response.headers["Location"] == f"/api/v1/scans/{scan['id']}"
    seen = {scan["state"]}
    deadline = time.monotonic() + 240
    while scan["state"] not in ("succeeded", "aborted", "failed", "interrupted") and time.monotonic() < deadline:
        scan = clinician.get(response.headers["Location"].removeprefix("/api/v1")).json()
        seen.add(scan["state"])
        time.sleep(0.02)
    assert scan["state"] == "succeeded" and scan["end_reason"] == "policy_stop", scan
    assert {"queued", "running", "retracting", "succeeded"} == seen, seen
    assert scan["verdict"]["success"] is True
    assert scan["progress"] == pytest.approx(1.0, abs=0.05)
    assert scan["software_version"] and scan["subject"]["id"] == "default"
    assert scan["metrics"]["max_fz_n"] < 8.0
    listing = clinician.get("/scans", params={"subject": "default"}).json()
    assert scan["id"] in [item["id"] for item in listing["items"]]
    episode = Episode(server.data / "recordings" / f"{scan['id']}.zarr")
    assert episode.complete and len(episode) > 100
    with server.client("admin") as admin:
        audit = admin.get("/audit").json()["items"]
    assert ("scan_start", scan["id"]) in [(e["action"], e["target"]) for e in audit]
    assert all(datetime.fromisoformat(e["at"]).tzinfo is not None for e in audit)  # every time carries its zone


def test_abort_mid_scan_retracts_at_the_next_control_step(server, clinician):
    scan = start(clinician).json()
    wait_for(clinician, scan["id"], scanning, what="scanned")
    response = clinician.post(f"/scans/{scan['id']}/abort")
    assert response.status_code == 202 and response.json()["state"] == "retracting"  # what the abort does now
    retracting = wait_for(clinician, scan["id"], lambda s: s["state"] != "running", what="left running")
    assert retracting["state"] == "retracting", retracting
    done = wait_terminal(clinician, scan["id"])
    assert done["state"] == "aborted" and done["end_reason"] == "abort_request"
    assert 0.0 <= done["metrics"]["abort_sim_delay_ms"] <= 1.0 + 1e-6
    assert done["metrics"]["abort_latency_ms"] >= 0.0
    # The recording: the step at the abort event commands the retract, and the probe ends ≥ 20 mm away.
    episode = Episode(server.data / "recordings" / f"{scan['id']}.zarr")
    (abort,) = [e for e in episode.events if e["kind"] == "abort"]
    t, state = episode["trace/t"], episode["trace/state"]
    assert np.all(state[t < abort["t"] - 1e-9] < EnvState.RETRACTING)
    assert state[np.searchsorted(t, abort["t"] - 1e-9)] == EnvState.RETRACTING
    obs_t, pose = episode["obs/t"], episode["obs/pose"]
    at_abort = pose[np.searchsorted(obs_t, abort["t"]) - 1, :3]
    assert np.linalg.norm(pose[-1, :3] - at_abort) >= 0.020
    assert episode["trace/true_fz_n"][-1] == 0.0
    again = clinician.post(f"/scans/{scan['id']}/abort")
    assert again.status_code == 409 and again.json()["errors"][0]["field"] == "scan_id"


def test_the_database_and_recordings_are_the_servers_users_alone(server, clinician):
    """Issue 29, item 10: nothing under the data folder is readable by another user."""
    scan = start(clinician, {**EXPERT, "options": {"max_duration_s": 1.0}}).json()
    wait_terminal(clinician, scan["id"])
    assert server.data.stat().st_mode & 0o777 == 0o700
    paths = [server.data / "console.db", *(server.data / "recordings").rglob("*")]
    assert len(paths) > 5
    loose = [str(p) for p in paths if p.stat().st_mode & 0o077]
    assert loose == [], loose[:5]


def test_abort_of_a_queued_scan_cancels_it_without_motion(server, clinician):
    first = start(clinician).json()
    queued = start(clinician).json()
    response = clinician.post(f"/scans/{queued['id']}/abort")
    assert response.status_code == 202 and response.json()["state"] == "aborted"
    clinician.post(f"/scans/{first['id']}/abort")
    wait_terminal(clinician, first["id"])
    cancelled = clinician.get(f"/scans/{queued['id']}").json()
    assert cancelled["state"] == "aborted" and cancelled["started_at"] is None
    assert not (server.data / "recordings" / f"{queued['id']}.zarr").exists()


def test_robot_stop_latches_until_reset(server, clinician):
    scan = start(clinician).json()
    wait_for(clinician, scan["id"], lambda s: s["state"] == "running", what="ran")
    with server.client("rater") as rater:  # any role may stop the robot
        stopped = rater.post("/robot/stop")
    assert stopped.status_code == 202 and stopped.json()["stopped"] is True
    done = wait_terminal(clinician, scan["id"])
    assert done["state"] == "aborted" and done["end_reason"] == "robot_stop"
    refused = clinician.post("/scans", json=EXPERT)
    assert refused.status_code == 409 and refused.json()["errors"][0]["field"] == "robot"
    assert clinician.get("/robot").json()["stopped"] is True
    assert clinician.post("/robot/reset").status_code == 200
    assert clinician.get("/robot").json()["stopped"] is False
    again = start(clinician).json()
    clinician.post(f"/scans/{again['id']}/abort")
    wait_terminal(clinician, again["id"])


def test_idempotency_keys(server, clinician, tmp_path):
    body = {"subject": "default", "policy": "expert", "options": {"seed": 5, "max_duration_s": 2.0}}
    first = start(clinician, body, **{"Idempotency-Key": "order-1"})
    second = start(clinician, body, **{"Idempotency-Key": "order-1"})
    assert second.json()["id"] == first.json()["id"]
    assert second.headers["Location"] == first.headers["Location"]
    different = clinician.post("/scans", json={**body, "options": {"seed": 6}}, headers={"Idempotency-Key": "order-1"})
    assert different.status_code == 422 and different.json()["errors"][0]["field"] == "header.Idempotency-Key"
    with server.client("integration") as other:  # keys are scoped to the caller
        theirs = start(other, body, **{"Idempotency-Key": "order-1"})
    assert theirs.json()["id"] != first.json()["id"]
    for scan in (first.json(), theirs.json()):
        wait_terminal(clinician, scan["id"])


@pytest.fixture(params=["sqlite", pytest.param("postgresql", marks=pytest.mark.slow)])
def database_url(request) -> str | None:
    """The persistence tests run on both databases (PostgreSQL: a fresh database each; ≈ 2 min
    in all, so in `make test-slow`: the default suite keeps PostgreSQL in
    test_a_sensor_fault_is_recorded_on_postgresql and tests/test_server_deploy.py)."""
    return request.getfixturevalue("postgres").new_database() if request.param == "postgresql" else None


def scan_states(server: LiveServer) -> dict[str, str]:
    engine = sqlalchemy.create_engine(server.database_url)
    with engine.connect() as connection:
        if engine.dialect.name == "sqlite":
            assert connection.exec_driver_sql("PRAGMA integrity_check").scalar() == "ok"
        states = dict(connection.exec_driver_sql("SELECT id, state FROM scans").fetchall())
    engine.dispose()
    return states


def test_idempotency_in_flight_and_across_a_restart(tmp_path, database_url):
    server = LiveServer(tmp_path / "console", "--unpaced", database_url=database_url).start()
    body = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 2.0}}
    try:
        with server.client("integration") as client:
            first = start(client, body, **{"Idempotency-Key": "restart-1"}).json()
            ended = wait_terminal(client, first["id"])
        # A request with this key still in flight (its row claimed, no scan yet) → 409, nothing queued.
        engine = sqlalchemy.create_engine(server.database_url)
        body_hash = hashlib.sha256(json.dumps(ScanCreate(**body).model_dump(mode="json"), sort_keys=True).encode())
        with engine.begin() as connection:
            connection.execute(
                sqlalchemy.text(
                    "INSERT INTO idempotency_keys (caller, key, body_hash, created_at, in_flight) "
                    "SELECT created_by, 'order-2', :hash, CURRENT_TIMESTAMP, true FROM scans WHERE id = :id"
                ),
                {"hash": body_hash.hexdigest(), "id": first["id"]},
            )
        engine.dispose()
        with server.client("integration") as client:
            in_flight = client.post("/scans", json=body, headers={"Idempotency-Key": "order-2"})
        assert in_flight.status_code == 409 and in_flight.json()["errors"][0]["field"] == "header.Idempotency-Key"
        assert list(scan_states(server)) == [first["id"]]
        server.stop()
        server.start()
        with server.client("integration") as client:
            again = start(client, body, **{"Idempotency-Key": "restart-1"})
            different = client.post("/scans", json={**body, "options": {}}, headers={"Idempotency-Key": "restart-1"})
        assert again.status_code == 202 and again.headers["Location"] == f"/api/v1/scans/{first['id']}"
        assert again.json()["id"] == first["id"] and again.json()["state"] == ended["state"]
        assert different.status_code == 422
    finally:
        server.kill()


def test_bad_input_names_the_field_and_changes_nothing(server, clinician):
    before = clinician.get("/scans", params={"limit": 100}).json()["items"]
    cases = [
        ({"subject": "nobody", "policy": "expert"}, "body.subject"),
        ({"subject": "default", "policy": "nonsense"}, "body.policy"),
        ({"subject": "default", "options": {"seed": -1}}, "body.options.seed"),
        ({"subject": "default", "options": {"speed": 2}}, "body.options.speed"),
        ({"policy": "expert"}, "body.subject"),
    ]
    for body, field in cases:
        response = clinician.post("/scans", json=body, headers={"Idempotency-Key": f"bad-{field}"})
        assert response.status_code == 422, (body, response.text)
        assert response.headers["content-type"].startswith("application/problem+json")
        assert field in [e["field"] for e in response.json()["errors"]], response.json()
    assert clinician.get("/scans", params={"limit": 100}).json()["items"] == before
    # The keys of rejected requests were not kept: a valid body may use them.
    ok = start(clinician, {**EXPERT, "options": {"max_duration_s": 1.0}}, **{"Idempotency-Key": "bad-body.subject"})
    wait_terminal(clinician, ok.json()["id"])
    assert clinician.get("/scans", params={"cursor": "!!"}).json()["errors"][0]["field"] == "query.cursor"
    assert clinician.get("/scans/unknown").status_code == 404


def test_safety_settings_only_tighten(server):
    """The tightened limit is restored to the defaults afterwards, so the scans of the tests that
    run after this one on the shared server (whichever they are) run at the defaults."""
    with server.client("admin") as admin:
        limits = admin.get("/safety").json()
        try:
            looser = admin.put("/safety", json={"abort_force_n": limits["abort_force_n"] + 5})
            assert looser.status_code == 422 and "abort_force_n" in looser.text
            assert admin.get("/safety").json() == limits
            tighter = admin.put("/safety", json={"abort_force_n": 12.0})
            assert tighter.status_code == 200 and tighter.json()["abort_force_n"] == 12.0
            back = admin.put("/safety", json={"abort_force_n": limits["abort_force_n"]})
            assert back.status_code == 422 and admin.get("/safety").json()["abort_force_n"] == 12.0
            unknown = admin.put("/safety", json={"bravery": 1})
            assert unknown.status_code == 422 and "bravery" in unknown.text
        finally:
            assert admin.post("/safety/defaults").status_code == 200


def test_a_limit_stops_tightening_where_no_scan_could_run_and_the_defaults_come_back(server, clinician):
    """Issue 29, item 5: a 0 N force limit (or an abort force that breathing reaches) is refused,
    so no change leads into a dead end; restoring the defaults is audited and waits for the robot."""
    with server.client("admin") as admin:
        before = admin.get("/safety").json()
        zero = admin.put("/safety", json={"max_desired_force_n": 0.0})
        assert zero.status_code == 422 and zero.json()["errors"][0]["field"] == "body.max_desired_force_n", zero.text
        squeezed = admin.put("/safety", json={"abort_force_n": 9.0})  # an 8 N request and breathing reach 9 N
        assert squeezed.status_code == 422 and squeezed.json()["errors"][0]["field"] == "body.abort_force_n"
        assert admin.get("/safety").json() == before  # a refused change changes nothing
        both = admin.put("/safety", json={"max_desired_force_n": 5.0, "abort_force_n": 9.0})
        assert both.status_code == 200, both.text
        running = start(clinician).json()
        wait_for(clinician, running["id"], lambda s: s["state"] == "running", what="ran")
        busy = admin.post("/safety/defaults")
        assert busy.status_code == 409 and busy.json()["errors"][0]["field"] == "robot"
        clinician.post(f"/scans/{running['id']}/abort")
        wait_terminal(clinician, running["id"])
        restored = admin.post("/safety/defaults")
        assert restored.status_code == 200 and restored.json() == SafetyLimits().model_dump(mode="json")
        assert admin.get("/safety").json() == restored.json()
        entry = next(a for a in admin.get("/audit").json()["items"] if a["action"] == "safety_defaults")
    assert entry["detail"]["replaced"]["abort_force_n"] == 9.0 and entry["actor"]


def test_limits_stored_before_a_bound_rose_hold_every_scan_until_the_defaults_are_restored(tmp_path):
    """A database that kept a 0 N limit from before the bounds: no scan queues on it (409 naming
    ``safety``), and the defaults come back without editing the database."""
    from server.db import Database, migrate
    from server.manager import Conflict, current_limits

    url = f"sqlite:///{tmp_path / 'old.db'}"
    migrate(url)
    db = Database(url)
    db.put_setting("safety", {**SafetyLimits().model_dump(mode="json"), "max_desired_force_n": 0.0})
    with pytest.raises(Conflict, match="max_desired_force_n") as refused:
        current_limits(db)
    assert refused.value.field == "safety" and "safety/defaults" in str(refused.value)
    db.put_setting("safety", {})  # what POST /safety/defaults writes
    assert current_limits(db) == SafetyLimits()


def test_sigterm_retracts_and_ends_with_shutdown(tmp_path, database_url):
    server = LiveServer(tmp_path / "console", "--unpaced", database_url=database_url).start()
    try:
        with server.client("clinician") as client:
            scan = start(client).json()
            wait_for(client, scan["id"], scanning, what="scanned")
        assert server.stop() in (0, -signal.SIGTERM)  # uvicorn re-raises the signal after a graceful exit
        assert "Application shutdown complete" in server.log.read_text()
        server.start()
        with server.client("clinician") as client:
            ended = client.get(f"/scans/{scan['id']}").json()
        assert ended["state"] == "aborted" and ended["end_reason"] == "shutdown", ended
        assert Episode(server.data / "recordings" / f"{scan['id']}.zarr").complete
    finally:
        server.kill()


@pytest.mark.parametrize("kills", [2, pytest.param(5, marks=pytest.mark.slow)])  # five: make test-slow
def test_sigkill_at_random_moments_leaves_interrupted_readable_scans(tmp_path, database_url, kills):
    server = LiveServer(tmp_path / "console", "--unpaced", database_url=database_url).start()
    rng = random.Random(7)
    killed = []
    try:
        for _seed in range(kills):
            with server.client("clinician") as client:
                scan = start(client, {**EXPERT, "options": {"seed": _seed}}).json()
            time.sleep(rng.uniform(0.2, 6.0))
            server.kill()
            killed.append(scan["id"])
            server.start()
            with server.client("clinician") as client:
                after = client.get(f"/scans/{scan['id']}").json()
            assert after["state"] == "interrupted" and after["end_reason"] is None, after  # not known: none claimed
            recording = server.data / "recordings" / f"{scan['id']}.zarr"
            if recording.exists():
                episode = Episode(recording)
                for name in ("obs/t", "obs/us", "trace/t"):
                    assert len(episode[name]) == episode.committed[name]
        states = scan_states(server)
        assert [states[i] for i in killed] == ["interrupted"] * kills
    finally:
        server.kill()


def test_a_scan_that_asks_for_heartbeats_retracts_without_them(server, clinician):
    # Kept alive: heartbeats every 0.1 s from a thread of their own, against a 3 s timeout, so a
    # loaded machine that stalls this process for a second (CI did) still keeps the scan alive;
    # 20 s of scan take far longer than 3 s of wall time, so without them it would have ended.
    options = {"heartbeat_timeout_s": 3.0, "max_duration_s": 20.0}
    kept = start(clinician, {**EXPERT, "options": options}).json()
    answers: list[int] = []
    done = threading.Event()

    def beat() -> None:
        with server.client("clinician") as beating:
            while not done.wait(0.1):
                answers.append(beating.post(f"/scans/{kept['id']}/heartbeat").status_code)

    beater = threading.Thread(target=beat, daemon=True)
    beater.start()
    scan = wait_terminal(clinician, kept["id"])
    done.set()
    beater.join(10)
    assert scan["end_reason"] == "did_not_stop", scan  # ran its 20 s: the heartbeats kept it alive
    assert 204 in answers and set(answers) <= {204, 409}, set(answers)  # 409 before it ran and after it ended
    options = {"heartbeat_timeout_s": 0.5, "max_duration_s": 6.0}
    with server.client("integration") as other:  # only the client that started it sends its heartbeats
        assert other.post(f"/scans/{kept['id']}/heartbeat").status_code == 403
    lost = start(clinician, {**EXPERT, "options": {**options, "faults": {"at_s": 2.0, "client": "silent"}}}).json()
    while clinician.get(f"/scans/{lost['id']}").json()["state"] in ("queued", "running"):
        clinician.post(f"/scans/{lost['id']}/heartbeat")
        time.sleep(0.1)
    ended = wait_terminal(clinician, lost["id"])
    assert ended["state"] == "failed" and ended["end_reason"] == "safety:heartbeat", ended
    assert 2.0 <= ended["metrics"]["sim_time_s"] < 6.0


@pytest.mark.parametrize(
    ("faults", "end_reason"),
    [
        ({"sensor": "wrench_nan"}, "safety:sensor_fault"),
        ({"policy": "silent"}, "safety:policy_output"),  # lockstep: no chunk is a refused one, not a late one
        ({"policy": "nan"}, "safety:policy_output"),
        ({"policy": "raise"}, "safety:watchdog"),  # nothing submitted: the stream runs dry
        ({"process": "crash"}, "crash"),
    ],
)
def test_injected_faults_become_a_hold_or_a_retract(server, clinician, faults, end_reason):
    body = {**EXPERT, "options": {"max_duration_s": 20.0, "faults": {"at_s": 6.0, **faults}}}
    ended = wait_terminal(clinician, start(clinician, body).json()["id"])
    assert ended["state"] == "failed" and ended["end_reason"] == end_reason, ended
    assert clinician.get("/robot").json()["loop_alive"] is True  # the loop survives a crashed scan
    if end_reason != "crash":
        kinds = [e["kind"] for e in ended["safety_events"]]
        assert end_reason.removeprefix("safety:") in kinds


def test_fault_injection_is_refused_unless_enabled(tmp_path):
    server = LiveServer(tmp_path / "console", "--unpaced").start()
    try:
        with server.client("clinician") as client:
            response = client.post("/scans", json={**EXPERT, "options": {"faults": {"process": "kill"}}})
            assert response.status_code == 422 and response.json()["errors"][0]["field"] == "body.options.faults"
            assert client.get("/scans").json()["items"] == []
    finally:
        server.kill()


def test_live_pacing_follows_the_wall_clock(tmp_path):
    """The one paced test: 3 s of scan take about 3 s of wall time, the policy (in a process of
    its own) is asked ``WallClockPacer.ask_ahead_steps`` steps ahead; the same scan with three
    viewers that subscribe and never read takes not much longer (the machine's load is what it
    is: the comparison, not a wall-clock figure, is the test); an abort reaches the loop within a
    control step of simulated time."""
    server = LiveServer(tmp_path / "console").start()
    body = {"subject": "default", "policy": "scripted", "options": {"max_duration_s": 3.0}}
    try:
        with server.client("clinician") as client:
            alone = wait_terminal(client, start(client, body).json()["id"])
            started, stopped = (datetime.fromisoformat(alone[k]) for k in ("started_at", "ended_at"))
            alone_wall_s = (stopped - started).total_seconds()
            assert alone_wall_s >= 0.95 * alone["metrics"]["sim_time_s"]
            assert alone["metrics"]["sim_time_s"] >= 3.0
            assert alone["metrics"]["wall_time_s"] >= 0.95 * alone["metrics"]["sim_time_s"]
            # how late steps ran (and how many a loop that fell behind skipped) depends on the machine's
            # load: benchmarks/console.py measures it; here only that the scan reports them
            assert {"lag_p99_ms", "max_lag_ms", "skipped_steps"} <= alone["metrics"].keys()
            episode = Episode(tmp_path / "console" / "recordings" / f"{alone['id']}.zarr")
            asked_ahead = np.round(episode["chunks/t"] / 0.1) - episode["chunks/obs_index"]
            assert episode.attrs["paced"] is True and asked_ahead[0] == 0  # the first chunk: before the clock
            # asked up to the lead ahead, never after it was needed; how far ahead each request could be
            # made depends on how long the policy's previous answer took (wall time, the machine's load)
            lead = WallClockPacer().ask_ahead_steps
            assert asked_ahead.min() >= 0 and asked_ahead.max() <= lead and (asked_ahead[1:] >= 1).any()
            viewers = [telemetry(server.url, server.tokens["clinician"]) for _ in range(3)]
            watched = wait_terminal(client, start(client, body).json()["id"])
            started, stopped = (datetime.fromisoformat(watched[k]) for k in ("started_at", "ended_at"))
            watched_wall_s = (stopped - started).total_seconds()
            assert watched["metrics"]["sim_time_s"] >= 3.0
            assert watched_wall_s < 1.5 * alone_wall_s + 2.0, (watched_wall_s, alone_wall_s)  # held up: behind
            for viewer in viewers:
                viewer.close()
            scan = start(client, EXPERT).json()
            wait_for(client, scan["id"], lambda s: s["metrics"].get("sim_time_s", 0) > 1.0, what="ran 1 s")
            client.post(f"/scans/{scan['id']}/abort")
            aborted = wait_terminal(client, scan["id"])
        assert aborted["end_reason"] == "abort_request"
        assert 0.0 <= aborted["metrics"]["abort_sim_delay_ms"] <= 1.0 + 1e-6
        assert 0.0 <= aborted["metrics"]["abort_latency_ms"] < 1000.0
    finally:
        server.kill()


def test_a_console_scan_is_the_command_lines_episode(server, clinician, tmp_path):
    """Same subject, policy and seed: the console's recording equals ``run_scan``'s, row for row,
    also for the second scan of a policy the server keeps between scans. A paced scan runs every
    step through ``ScanEnv.tick`` (its pacer is a hook before each step), so the lockstep scan
    it is compared with does too: compiled runs equal it to round-off only (docs/control.md)."""
    options = {"seed": 4, "max_duration_s": 3.0}
    ids = [
        start(clinician, {"subject": "default", "policy": "scripted", "options": options}).json()["id"]
        for _ in range(2)
    ]
    for scan_id in ids:
        wait_terminal(clinician, scan_id)
    with server.client("admin") as admin:
        limits = SafetyLimits.from_json(admin.get("/safety").text)
    config = EnvConfig(max_duration_s=3.0, safety=limits, compiled_steps=False)
    run_scan(load_subject("default"), ScriptedPolicy(), config, 4, tmp_path / "cli.zarr")
    expected = Episode(tmp_path / "cli.zarr")
    for scan_id in ids:
        console = Episode(server.data / "recordings" / f"{scan_id}.zarr")
        for name in ("obs/pose", "obs/wrench", "obs/us", "trace/tau", "action/executed"):
            np.testing.assert_array_equal(console[name], expected[name], err_msg=name)


def test_the_default_policy_is_the_bundled_wide_recipe(server, clinician):
    """A scan that names no policy runs the product's, the wide recipe (decision 72); the paper's
    recipe is still offered."""
    response = start(clinician, {"subject": "default"})
    scan = response.json()
    assert scan["policy"] == "ultradp-wide" and scan["checkpoint_hash"] == file_sha256(checkpoint_path("ultradp-wide"))
    assert clinician.post(f"/scans/{scan['id']}/abort").status_code == 202
    assert wait_terminal(clinician, scan["id"])["state"] == "aborted"
    policies = clinician.get("/policies").json()
    assert policies["default"] == "ultradp-wide"
    for name in ("ultradp-wide", "ultradp"):
        assert {"name": name, "kind": "learned", "available": True} in policies["items"]


def wait_until(ask, done, timeout_s: float = 120.0):
    """``ask()`` again every 0.2 s until ``done(answer)``; that answer."""
    deadline = time.monotonic() + timeout_s
    while not done(answer := ask()):
        assert time.monotonic() < deadline, f"still {answer.text}"
        time.sleep(0.2)
    return answer


def test_ready_means_the_default_policy_is_loaded_and_warmed(server, tmp_path):
    """Issue 29, item 8: /readyz is ready only once the robot process has made the default
    policy and run it once (the first scan then starts at once); a default that cannot load
    keeps the server unready, and one the registry does not know is refused at start."""
    ready = httpx.get(f"{server.url}/readyz").json()
    assert ready["status"] == "ready" and ready["checks"]["robot"] and ready["checks"]["default_policy"]
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    live = LiveServer(tmp_path / "console", "--unpaced", "--default-policy", str(broken)).start(probe="/healthz")
    try:
        answer = wait_until(lambda: httpx.get(f"{live.url}/readyz"), lambda a: a.json()["checks"]["robot"])
        assert answer.status_code == 503 and answer.json()["checks"]["default_policy"] is False
    finally:
        live.kill()
    unknown = subprocess.run(
        [
            sys.executable,
            "-m",
            "ultradp.cli",
            "serve",
            "--data",
            str(tmp_path / "other"),
            "--default-policy",
            "nonesuch",
        ],
        capture_output=True,
        text=True,
        cwd=ROOT,
    )
    assert unknown.returncode != 0 and "--default-policy nonesuch" in unknown.stderr, unknown.stderr


def test_the_queue_is_bounded_and_a_cancelled_scan_frees_its_place(server, clinician):
    running = start(clinician).json()
    queued = [start(clinician).json() for _ in range(4)]
    full = clinician.post("/scans", json=EXPERT)
    assert full.status_code == 409 and full.json()["errors"][0]["field"] == "queue"
    assert clinician.get("/robot").json()["queued"] == 4
    assert clinician.post(f"/scans/{queued[0]['id']}/abort").json()["state"] == "aborted"
    assert clinician.get("/robot").json()["queued"] == 3
    queued.append(start(clinician).json())
    with server.client("operator") as operator:  # the robot stop cancels the queue and ends the scan
        operator.post("/robot/stop")
    for scan in [running, *queued[1:]]:
        ended = wait_terminal(clinician, scan["id"])
        assert ended["state"] == "aborted" and ended["end_reason"] == "robot_stop", ended
    assert clinician.post("/robot/reset").status_code == 200


def test_the_robot_abort_ends_the_running_scan_and_the_queue_without_a_latch(server, clinician):
    """POST /robot/abort (the console's Abort): whatever a client follows, the running scan
    retracts and every queued one is cancelled, in one call, audited; the robot is not latched."""
    running = start(clinician).json()
    wait_for(clinician, running["id"], lambda s: s["state"] == "running", what="ran")
    queued = [start(clinician).json() for _ in range(2)]
    with server.client("operator") as operator:  # a watcher that started none of them
        answer = operator.post("/robot/abort")
    assert answer.status_code == 202, answer.text
    result = answer.json()
    assert result["aborted"] == running["id"] and sorted(result["cancelled"]) == sorted(q["id"] for q in queued)
    assert result["stopped"] is False and result["queued"] == 0
    for scan in [running, *queued]:
        ended = wait_terminal(clinician, scan["id"])
        assert ended["state"] == "aborted" and ended["end_reason"] == "abort_request", ended
    idle = clinician.post("/robot/abort").json()  # nothing to abort: said so, not refused
    assert idle["aborted"] is None and idle["cancelled"] == [] and idle["current_scan"] is None
    with server.client("admin") as admin:
        audit = [a for a in admin.get("/audit").json()["items"] if a["action"] == "robot_abort"]
    assert audit[0]["target"] is None and audit[1]["target"] == running["id"]  # newest first
    assert sorted(audit[1]["detail"]["cancelled"]) == sorted(q["id"] for q in queued)
    again = start(clinician).json()  # no latch: the next scan runs
    wait_for(clinician, again["id"], lambda s: s["state"] == "running", what="ran")
    clinician.post(f"/scans/{again['id']}/abort")
    wait_terminal(clinician, again["id"])


def test_a_sensor_fault_is_recorded_on_postgresql(tmp_path, postgres):
    server = LiveServer(
        tmp_path / "console", "--unpaced", "--fault-injection", database_url=postgres.new_database()
    ).start()
    try:
        with server.client("clinician") as client:
            body = {**EXPERT, "options": {"max_duration_s": 10.0, "faults": {"at_s": 6.0, "sensor": "wrench_nan"}}}
            ended = wait_terminal(client, start(client, body).json()["id"])
        assert ended["state"] == "failed" and ended["end_reason"] == "safety:sensor_fault", ended
        assert "sensor_fault" in [e["kind"] for e in ended["safety_events"]]
    finally:
        server.kill()


def test_the_web_process_validates_a_learned_policy_without_loading_torch(server, clinician):
    """A scan of UltraDP: the web process validates the spec and reads the checkpoint's hash
    from its file (``describe``); only the robot process builds the policy and loads torch."""
    refused = clinician.post("/scans", json={"subject": "default", "policy": "ultradp:kappa=9"})
    assert refused.status_code == 422 and "kappa" in refused.text, refused.text
    scan = start(clinician, {"subject": "default", "policy": "ultradp", "options": {"max_duration_s": 1.0}}).json()
    assert scan["checkpoint_hash"] == file_sha256(checkpoint_path("ultradp"))
    web_process_maps = Path(f"/proc/{server.process.pid}/maps").read_text()
    assert "libtorch" not in web_process_maps
    assert wait_terminal(clinician, scan["id"])["state"] in ("succeeded", "failed")
