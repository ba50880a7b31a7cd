"""The comfort questionnaire in FHIR R4 (issues 10 and 29): a QuestionnaireResponse round-trips,
invalid ones (for the questionnaire, for FHIR R4, or not JSON at all: a NaN) get an
OperationOutcome naming the element and store nothing, a scan keeps one response (a repeat is
409, an amended one replaces it), and the summaries are right on known inputs."""

from __future__ import annotations

import json
import math

import pytest
from live_server import module_server, wait_terminal

from server.fhir import CANONICAL, summary

FHIR = {"Content-Type": "application/fhir+json"}


server = module_server("--unpaced")


@pytest.fixture(scope="module")
def scans(server):
    """Finished scans by two policies: five scripted, two expert (one response each at most)."""
    ids = {"scripted": [], "expert": []}
    with server.client("clinician") as client:
        for policy, count in (("scripted", 5), ("expert", 2)):
            for _ in range(count):
                body = {"subject": "default", "policy": policy, "options": {"max_duration_s": 2.0}}
                ids[policy].append(client.post("/scans", json=body).raise_for_status().json()["id"])
                wait_terminal(client, ids[policy][-1])  # one after another: the queue is bounded
    return ids


def response(scan_id: str, **answers) -> dict:
    values = {"comfort": 4, "perceived-safety": 5, "efficiency": 3, "pain": 1, "acceptance": 4, **answers}
    items = [{"linkId": k, "answer": [{"valueInteger": v}]} for k, v in values.items() if v is not None]
    items.append({"linkId": "comments", "answer": [{"valueString": "cold gel"}]})
    return {
        "resourceType": "QuestionnaireResponse",
        "status": "completed",
        "questionnaire": CANONICAL,
        "partOf": [{"reference": f"Procedure/{scan_id}"}],
        "subject": {"reference": "Patient/default"},
        "item": items,
    }


def test_a_questionnaire_response_round_trips(server, scans):
    with server.client("integration") as client:
        questionnaire = client.get("/fhir/Questionnaire/ultradp-comfort").json()
        assert questionnaire["url"] == CANONICAL and questionnaire["resourceType"] == "Questionnaire"
        assert client.get("/fhir/metadata").json()["fhirVersion"] == "4.0.1"
        sent = response(scans["scripted"][0])
        created = client.post("/fhir/QuestionnaireResponse", json=sent, headers=FHIR)
        assert created.status_code == 201 and created.headers["content-type"].startswith("application/fhir+json")
        read = client.get(created.headers["location"].removeprefix("/api/v1")).json()
    assert read == created.json() and read["id"] and {k: read[k] for k in sent} == sent


@pytest.mark.parametrize(
    ("change", "expression"),
    [
        ({"resourceType": "Patient"}, "QuestionnaireResponse.resourceType"),
        ({"status": "in-progress"}, "QuestionnaireResponse.status"),
        ({"item": [{"linkId": "pain", "answer": [{"valueInteger": 11}]}]},
         "QuestionnaireResponse.item[0].answer[0].valueInteger"),
        ({"item": [{"linkId": "mood", "answer": [{"valueInteger": 3}]}]}, "QuestionnaireResponse.item[0].linkId"),
        ({"partOf": [{"reference": "Procedure/no-such-scan"}]}, "QuestionnaireResponse.partOf[0].reference"),
        ({"subject": {"reference": "Patient/someone-else"}}, "QuestionnaireResponse.subject.reference"),
        # valid for no FHIR R4 server: an unknown element, a date that is not one, two value[x]
        ({"mood": "good"}, "QuestionnaireResponse.mood"),
        ({"authored": "yesterday"}, "QuestionnaireResponse.authored"),
        ({"item": [{"linkId": "pain", "answer": [{"valueInteger": 1, "valueString": "1"}]}]},
         "QuestionnaireResponse.item[0].answer[0]"),
        ({"extension": [{"valueDecimal": 1.5}]}, "QuestionnaireResponse.extension[0].url"),
    ],
)  # fmt: skip
def test_an_invalid_response_gets_an_operation_outcome_naming_the_element(server, scans, change, expression):
    with server.client("clinician") as client:
        before = client.get("/questionnaires/summary").json()
        sent = {**response(scans["expert"][0]), **change}
        refused = client.post("/fhir/QuestionnaireResponse", json=sent, headers=FHIR)
        assert refused.status_code == 422 and refused.headers["content-type"].startswith("application/fhir+json")
        outcome = refused.json()
        assert outcome["resourceType"] == "OperationOutcome"
        assert expression in [e for issue in outcome["issue"] for e in issue["expression"]], outcome
        assert client.get("/questionnaires/summary").json() == before  # nothing recorded
        assert client.post("/fhir/QuestionnaireResponse", content=b"{not json", headers=FHIR).status_code == 400


def test_a_nan_anywhere_is_refused_naming_its_element_and_nothing_is_stored(server, scans):
    sent = {**response(scans["expert"][0]), "extension": [{"url": "https://ultradp.invalid/x", "valueDecimal": 0.0}]}
    text = json.dumps(sent).replace('"valueDecimal": 0.0', '"valueDecimal": NaN')
    with server.client("clinician") as client:
        before = client.get("/questionnaires/summary").json()
        refused = client.post("/fhir/QuestionnaireResponse", content=text.encode(), headers=FHIR)
        assert refused.status_code == 422, refused.text
        issue = refused.json()["issue"][0]
        assert (
            issue["expression"] == ["QuestionnaireResponse.extension[0].valueDecimal"] and "NaN" in issue["diagnostics"]
        )
        infinite = text.replace("NaN", "-Infinity").encode()
        assert client.post("/fhir/QuestionnaireResponse", content=infinite, headers=FHIR).status_code == 422
        assert client.get("/questionnaires/summary").json() == before  # nothing recorded, every read still works


def test_a_scan_keeps_one_response_and_an_amended_one_replaces_it(server, scans):
    scan_id = scans["scripted"][4]
    with server.client("clinician") as client:
        first = client.post("/fhir/QuestionnaireResponse", json=response(scan_id, pain=2), headers=FHIR)
        assert first.status_code == 201
        summary_once = client.get("/questionnaires/summary").json()
        again = client.post("/fhir/QuestionnaireResponse", json=response(scan_id, pain=2), headers=FHIR)
        assert again.status_code == 409, again.text
        assert again.json()["issue"][0]["expression"] == ["QuestionnaireResponse.partOf[0].reference"]
        assert client.get("/questionnaires/summary").json() == summary_once  # counted once
        amended = client.post(
            "/fhir/QuestionnaireResponse", json={**response(scan_id, pain=7), "status": "amended"}, headers=FHIR
        )
        assert amended.status_code == 200, amended.text
        assert amended.json()["id"] == first.json()["id"] and amended.json()["meta"]["versionId"] == "2"
        read = client.get(first.headers["location"].removeprefix("/api/v1")).json()
        pains = client.get("/questionnaires/summary").json()["policies"]["scripted"]["pain"]
    assert read["status"] == "amended" and read["item"][3]["answer"][0]["valueInteger"] == 7
    assert pains["n"] == summary_once["policies"]["scripted"]["pain"]["n"]  # replaced, not added


def _pooled(before: dict, added: list[int]) -> dict:
    """The mean, sample SD and n of a summary's answers (``before``: mean, sd, n) with ``added``."""
    n_before = before["n"]
    total = n_before * (before["mean"] or 0.0) + sum(added)
    squares = (n_before - 1) * (before["sd"] or 0.0) ** 2 + n_before * (before["mean"] or 0.0) ** 2 if n_before else 0.0
    n = n_before + len(added)
    mean = total / n
    squares += sum(v * v for v in added)
    return {"mean": mean, "sd": math.sqrt((squares - n * mean * mean) / (n - 1)) if n > 1 else 0.0, "n": n}


def test_the_summary_is_right_on_known_inputs(server, scans):
    """Other tests of this module may have stored scripted responses on this server (or not:
    pytest-xdist may run them on another worker), so the expectation pools what the summary
    said before with the answers added here; no other test stores an expert response."""
    known = [("scripted", 1, 3), ("scripted", 2, 4), ("scripted", 3, 5), ("expert", 0, 2)]  # policy, scan, comfort
    with server.client("clinician") as client:
        before = client.get("/questionnaires/summary").json()["policies"]
        for policy, k, comfort in known:
            sent = response(scans[policy][k], comfort=comfort)
            assert client.post("/fhir/QuestionnaireResponse", json=sent, headers=FHIR).status_code == 201
        document = client.get("/questionnaires/summary").json()["policies"]
        png = client.get("/questionnaires/summary", params={"format": "png"})
    scripted_before = before.get("scripted", {}).get("comfort", {"mean": None, "sd": None, "n": 0})
    assert document["scripted"]["comfort"] == pytest.approx(_pooled(scripted_before, [3, 4, 5]))
    assert document["expert"]["comfort"] == {"mean": 2.0, "sd": 0.0, "n": 1}
    assert png.headers["content-type"] == "image/png" and png.content.startswith(b"\x89PNG")


def test_summary_statistics_on_known_inputs_without_a_server():
    rows = [("a", {"pain": 0, "comfort": 5}), ("a", {"pain": 4, "comfort": 3}), ("b", {"pain": 10})]
    document = summary(rows)["policies"]
    assert document["a"]["pain"] == {"mean": 2.0, "sd": pytest.approx(2.8284271), "n": 2}
    assert document["a"]["comfort"]["mean"] == 4.0 and document["b"]["comfort"] == {"mean": None, "sd": None, "n": 0}
