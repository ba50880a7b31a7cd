"""The campaign's fuzzing rows (docs/reliability-plan.md, ``fuzz-stateless`` and ``fuzz-stateful``).

**Stateless**: schemathesis against the live console's own OpenAPI document
(``/api/v1/openapi.json``), every operation, positive and negative generation, each generated
case sent once with the clinician's and once with the admin's token (between them every route
admits one of the two, or neither). **Stateful**: seeded random sequences of create subject →
start scan (policy ``scripted``, 1–2 s) → get → abort or wait for its end → replay → questionnaire
→ read it back, with a second scan cancelled while queued and invalid steps mixed in (a
duplicate or invalid subject, an unknown subject or policy, a reused Idempotency-Key, an early
questionnaire, a second abort, an unknown id, answers out of range, the wrong subject). The
OpenAPI document has no links for schemathesis to follow, and a questionnaire needs a finished
scan, which no link can wait for; subject ids are random, so runs on one console never collide.

Every answer is judged alike (:func:`judge`): no 5xx; every 4xx a problem document naming the
field (the FHIR routes: an OperationOutcome naming the element); a rejected request changes no
state (:func:`snapshot` before and after). A sequence's step also has to be answered as planned
(a valid step accepted, an invalid one refused).
"""

from __future__ import annotations

import functools
import json
import random
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import requests
import schemathesis
import sqlalchemy
from hypothesis import HealthCheck, Verbosity, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from sqlalchemy.pool import NullPool

from reliability.live import TERMINAL, LiveServer
from server.fhir import CANONICAL
from ultradp.sim.subject import load_subject, neck_circumference_band_m

ROLES_TRIED = ("clinician", "admin")  # between them every route admits one of the two, or neither
STATUS_5XX, NO_FIELD, STATE_CHANGED, UNEXPECTED = "status_5xx", "problems_without_field", "state_changed", "unexpected"
MAX_FAILURES = 20  # failure descriptions kept per row
TIMEOUT_S = 60.0  # per request: the first scan of a learned policy loads its checkpoint while the request waits
Finding = tuple[str, str]  # (kind, what happened)


@functools.lru_cache(maxsize=8)
def _engine(url: str) -> sqlalchemy.Engine:
    return sqlalchemy.create_engine(url, poolclass=NullPool)


def snapshot(live: LiveServer) -> dict:
    """What a request could change: rows that exist, settings, keys, tokens, sessions, the audit log,
    ratings (not a scan's own progress, which the scan loop moves on its own)."""
    with _engine(live.database_url).connect() as c:
        return {
            "scans": sorted(c.exec_driver_sql("SELECT id, policy, subject_id FROM scans").fetchall()),
            "subjects": sorted(c.exec_driver_sql("SELECT id FROM subjects").fetchall()),
            "keys": sorted(c.exec_driver_sql("SELECT caller, key FROM idempotency_keys").fetchall()),
            "settings": sorted(c.exec_driver_sql("SELECT key, value FROM settings").fetchall()),
            "tokens": sorted(c.exec_driver_sql("SELECT id, revoked_at FROM tokens").fetchall()),
            "sessions": c.exec_driver_sql("SELECT count(*) FROM sessions").scalar(),
            "audit": c.exec_driver_sql("SELECT count(*) FROM audit_log").scalar(),
            "questionnaires": c.exec_driver_sql("SELECT count(*) FROM questionnaire_responses").scalar(),
            "rating_sessions": sorted(c.exec_driver_sql("SELECT id, closed_at FROM rating_sessions").fetchall()),
            "ratings": sorted(c.exec_driver_sql("SELECT id, score, comment FROM rating_items").fetchall()),
        }


def changed(before: dict, after: dict) -> list[str]:
    """The parts of two snapshots that differ."""
    return [name for name in before if before[name] != after[name]]


def judge(what: str, status: int, content_type: str, text: str, before: dict, after: dict) -> list[Finding]:
    """The findings on one answer (``what``: the request, for the report): a 5xx; a 4xx that is
    no problem document naming the field (FHIR: no OperationOutcome naming the element); a 4xx
    after which ``snapshot`` differs."""
    where = f"{what} → {status}"
    if status >= 500:
        return [(STATUS_5XX, f"{where}: {text[:160]}")]
    if status < 400:
        return []
    findings = []
    try:
        document = json.loads(text)
    except ValueError:
        document = None
    document = document if isinstance(document, dict) else {}
    if content_type.startswith("application/fhir+json"):  # the FHIR routes answer in FHIR's terms
        issues = document.get("issue")
        named = (
            document.get("resourceType") == "OperationOutcome"
            and isinstance(issues, list)
            and issues
            and all(isinstance(i, dict) and i.get("diagnostics") and i.get("expression") for i in issues)
        )
    else:
        errors = document.get("errors")
        named = (
            content_type.startswith("application/problem+json")
            and document.get("status") == status
            and document.get("detail")
            and isinstance(errors, list)
            and errors
            and all(isinstance(e, dict) and e.get("field") and e.get("message") for e in errors)
        )
    if not named:
        findings.append((NO_FIELD, f"{where} {content_type or 'no content type'}: {text[:160]}"))
    if parts := changed(before, after):
        findings.append((STATE_CHANGED, f"{where} changed {', '.join(parts)}"))
    return findings


def check(case, live: LiveServer) -> list[Finding]:
    """Send a schemathesis case with each of :data:`ROLES_TRIED`'s tokens; the findings (:func:`judge`;
    no answer within :data:`TIMEOUT_S` is one too)."""
    findings = []
    for role in ROLES_TRIED:
        before = snapshot(live)
        what = f"{role}: {case.as_curl_command()[:300]}"
        try:
            response = case.call(
                base_url=live.url, headers={"Authorization": f"Bearer {live.tokens[role]}"}, timeout=TIMEOUT_S
            )
        except requests.RequestException as error:
            findings.append((UNEXPECTED, f"{what}: no answer ({type(error).__name__})"))
            continue
        content_type = {k.lower(): v for k, v in response.headers.items()}.get("content-type", [""])[0]
        text = response.content.decode(errors="replace")  # a PNG answer is no text
        findings += judge(what, response.status_code, content_type, text, before, snapshot(live))
    return findings


def api_schema(live: LiveServer):
    """The live server's own OpenAPI document, as schemathesis loads it."""
    document = httpx.get(f"{live.url}/api/v1/openapi.json", headers={"Authorization": f"Bearer {live.tokens['admin']}"})
    return schemathesis.openapi.from_dict(document.raise_for_status().json())


def fuzz_operations(schema, mode: GenerationMode, examples: int, on_case: Callable) -> tuple[int, int]:
    """Run ``on_case(case)`` on up to ``examples`` generated cases of every operation of
    ``schema`` in ``mode``; returns (operations fuzzed, operations). An operation that has no
    input of the mode (negative: one without parameters) is not fuzzed."""
    operations = [result.ok() for result in schema.get_all_operations()]
    fuzzed = 0
    for operation in operations:

        @given(case=operation.as_strategy(mode))
        @settings(
            max_examples=examples,
            deadline=None,
            suppress_health_check=list(HealthCheck),
            database=None,
            verbosity=Verbosity.quiet,
        )
        def run(case):
            on_case(case)

        try:
            run()
            fuzzed += 1
        except Unsatisfiable:
            pass
    return fuzzed, len(operations)


@dataclass
class Tally:
    """A row's counts and its first :data:`MAX_FAILURES` findings."""

    id: str
    cases: int = 0
    counts: dict[str, int] = field(
        default_factory=lambda: dict.fromkeys((STATUS_5XX, NO_FIELD, STATE_CHANGED, UNEXPECTED), 0)
    )
    failures: list[str] = field(default_factory=list)

    def add(self, findings: list[Finding]) -> None:
        for kind, text in findings:
            self.counts[kind] += 1
            if len(self.failures) < MAX_FAILURES:
                self.failures.append(f"{kind}: {text}")

    def row(self, **extra) -> dict:
        return {
            "id": self.id,
            "cases": self.cases,
            **extra,
            "status_5xx": self.counts[STATUS_5XX],
            "problems_without_field": self.counts[NO_FIELD],
            "state_changed_by_rejection": self.counts[STATE_CHANGED],
            "held": not any(self.counts.values()),
            "failures": self.failures,
        }


def stateless(live: LiveServer, examples: int) -> dict:
    """The ``fuzz-stateless`` row: ``cases`` counts generated cases (each sent once per role)."""
    tally = Tally("fuzz-stateless")

    def on_case(case) -> None:
        tally.cases += 1
        tally.add(check(case, live))

    schema = api_schema(live)
    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
        fuzzed, operations = fuzz_operations(schema, mode, examples, on_case)
        if mode == GenerationMode.POSITIVE and fuzzed < operations:
            tally.add([(UNEXPECTED, f"only {fuzzed} of {operations} operations had valid input")])
    return tally.row()


# ---------------------------------------------------------------------------------- stateful
FHIR_HEADERS = {"Content-Type": "application/fhir+json"}


def subject_document(subject_id: str, rng: random.Random) -> dict:
    """A valid subject document: the default subject with another id, sex, age and BMI (and a
    neck circumference that fits them)."""
    document = load_subject("default").model_dump(mode="json")
    sex, bmi = rng.choice(("female", "male")), round(rng.uniform(17.0, 39.0), 1)
    low, high = neck_circumference_band_m(sex, bmi)
    document.update(
        id=subject_id,
        sex=sex,
        bmi=bmi,
        age_years=round(rng.uniform(18.0, 90.0), 1),
        neck_circumference_m=round((low + high) / 2, 4),
    )
    return document


def questionnaire(scan_id: str, subject_id: str, **answers) -> dict:
    """A QuestionnaireResponse of a finished scan (``answers`` override the valid defaults)."""
    values = {"comfort": 4, "perceived-safety": 5, "efficiency": 3, "pain": 1, "acceptance": 4, **answers}
    return {
        "resourceType": "QuestionnaireResponse",
        "status": "completed",
        "questionnaire": CANONICAL,
        "partOf": [{"reference": f"Procedure/{scan_id}"}],
        "subject": {"reference": f"Patient/{subject_id}"},
        "item": [{"linkId": k, "answer": [{"valueInteger": v}]} for k, v in values.items()],
    }


class Sequence:
    """One sequence's requests, each judged (:func:`judge`) and held to the status planned for it."""

    def __init__(self, live: LiveServer, client: httpx.Client, tally: Tally):
        self.live, self.client, self.tally = live, client, tally

    def send(self, expected: tuple[int, ...], method: str, path: str, **kwargs) -> httpx.Response:
        before = snapshot(self.live)
        response = self.client.request(method, path, **kwargs)
        self.tally.cases += 1
        what = f"{method} {path[:80]}"
        findings = judge(
            what,
            response.status_code,
            response.headers.get("content-type", ""),
            response.text,
            before,
            snapshot(self.live),
        )
        if response.status_code not in expected:
            findings.append((UNEXPECTED, f"{what} → {response.status_code}, planned {expected}: {response.text[:120]}"))
        self.tally.add(findings)
        return response


def ended(steps: Sequence, scan_id: str, timeout_s: float = 120.0) -> bool:
    """Wait for the scan's end; then its replay (a 404 for a scan cancelled while queued: it has
    no recording) and a second abort (409) are judged. False if it never ends."""
    deadline = time.monotonic() + timeout_s
    while (scan := steps.client.get(f"/scans/{scan_id}").json())["state"] not in TERMINAL:
        if time.monotonic() > deadline:
            steps.tally.add([(UNEXPECTED, f"scan {scan_id} never ended: {scan['state']}")])
            return False
        time.sleep(0.1)
    steps.send((200,) if scan["started_at"] is not None else (404,), "GET", f"/scans/{scan_id}/replay")
    steps.send((409,), "POST", f"/scans/{scan_id}/abort")
    return True


def sequence(live: LiveServer, client: httpx.Client, rng: random.Random, tally: Tally) -> None:
    """One random sequence (see the module docstring); stops early once a valid step is refused."""
    steps = Sequence(live, client, tally)
    subject_id = f"fz-{uuid.uuid4().hex[:12]}"
    document = subject_document(subject_id, rng)
    if rng.random() < 0.3:
        steps.send((422,), "POST", "/subjects", json={**document, "age_years": rng.choice((5.0, 140.0, "old"))})
    if steps.send((201,), "POST", "/subjects", json=document).status_code != 201:
        return
    if rng.random() < 0.3:
        steps.send((409,), "POST", "/subjects", json=document)
    options = {"max_duration_s": rng.choice((1.0, 1.5, 2.0)), "seed": rng.randrange(1000)}
    if rng.random() < 0.3:
        body = rng.choice(({"subject": f"no-{subject_id}", "policy": "scripted"},
                           {"subject": subject_id, "policy": "no-such-policy"},
                           {"subject": subject_id, "policy": "scripted",
                            "options": {"max_duration_s": 0.1}}))  # fmt: skip
        steps.send((422,), "POST", "/scans", json=body)
    key = {"Idempotency-Key": uuid.uuid4().hex}
    started = steps.send(
        (202,), "POST", "/scans", json={"subject": subject_id, "policy": "scripted", "options": options}, headers=key
    )
    if started.status_code != 202:
        return
    scan_id = started.json()["id"]
    if rng.random() < 0.3:
        steps.send((422,), "POST", "/scans", json={"subject": subject_id, "policy": "expert"}, headers=key)
    steps.send((200,), "GET", f"/scans/{scan_id}")
    if rng.random() < 0.3:
        steps.send((404, 422), "GET", f"/scans/{rng.choice(('no-such-scan', 'x' * 40, scan_id[:-1] + '-'))}")
    scan = steps.client.get(f"/scans/{scan_id}").json()
    if rng.random() < 0.3 and scan["state"] not in TERMINAL:  # too early (201: it ended meanwhile)
        steps.send(
            (422, 201),
            "POST",
            "/fhir/QuestionnaireResponse",
            json=questionnaire(scan_id, subject_id),
            headers=FHIR_HEADERS,
        )
    if rng.random() < 0.2:  # a second scan, queued behind the first: its abort cancels it without motion
        queued = steps.send(
            (202,), "POST", "/scans", json={"subject": subject_id, "policy": "scripted", "options": options}
        )
        if queued.status_code == 202:
            steps.send((202,), "POST", f"/scans/{queued.json()['id']}/abort")
            ended(steps, queued.json()["id"])
    if rng.random() < 0.5:
        steps.send((202, 409), "POST", f"/scans/{scan_id}/abort")  # 409: it ended meanwhile
    if not ended(steps, scan_id):
        return
    if rng.random() < 0.3:
        wrong = rng.choice(({"pain": 11}, {"comfort": 0}, {"acceptance": "yes"}))
        steps.send(
            (422,),
            "POST",
            "/fhir/QuestionnaireResponse",
            json=questionnaire(scan_id, subject_id, **wrong),
            headers=FHIR_HEADERS,
        )
    if rng.random() < 0.3:
        steps.send(
            (422,), "POST", "/fhir/QuestionnaireResponse", json=questionnaire(scan_id, "default"), headers=FHIR_HEADERS
        )
    answered = steps.send(
        (201,), "POST", "/fhir/QuestionnaireResponse", json=questionnaire(scan_id, subject_id), headers=FHIR_HEADERS
    )
    if answered.status_code == 201:
        steps.send((200,), "GET", answered.headers["location"].removeprefix("/api/v1"))


def release_robot(live: LiveServer, timeout_s: float = 120.0) -> None:
    """Stop the robot (ending whatever runs or waits) and reset it once nothing moves."""
    with live.client("admin") as admin:
        admin.post("/robot/stop").raise_for_status()
        deadline = time.monotonic() + timeout_s
        while admin.post("/robot/reset").status_code == 409:  # a scan still retracts
            if time.monotonic() > deadline:
                raise TimeoutError(f"the robot could not be reset within {timeout_s} s")
            time.sleep(0.2)


def stateful(live: LiveServer, sequences: int, seed: int = 0) -> dict:
    """The ``fuzz-stateful`` row: ``sequences`` random sequences (seeds ``seed`` …), on a robot
    released first (:func:`release_robot`); ``cases`` counts requests judged."""
    tally = Tally("fuzz-stateful")
    release_robot(live)
    with live.client("clinician") as client:
        for k in range(sequences):
            try:
                sequence(live, client, random.Random(seed + k), tally)
            except httpx.HTTPError as error:  # the sequence cannot go on
                tally.add([(UNEXPECTED, f"sequence {seed + k}: no answer ({type(error).__name__}: {error})")])
    return tally.row(sequences=sequences)


def fuzz(out: Path, examples: int = 15, stateful_steps: int = 0) -> dict:
    """Both rows on a console of their own (data in ``out/fuzz-console``): ``examples`` cases per
    operation and generation mode; ``stateful_steps`` sequences of the stateful row (0: no
    stateful row)."""
    live = LiveServer(out / "fuzz-console", "--unpaced").start()
    try:
        rows = [stateless(live, examples)]
        if stateful_steps:
            rows.append(stateful(live, stateful_steps))
    finally:
        live.kill()
    return {"rows": rows, "held": all(row["held"] for row in rows)}
