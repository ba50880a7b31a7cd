"""The comfort questionnaire in FHIR R4 (issue 10): a QuestionnaireResponse round-trips, invalid
ones get an OperationOutcome naming the element, and the summaries are right on known inputs."""

from __future__ import annotations

import statistics

import pytest
from live_server import module_server, wait_terminal

from server.fhir import CANONICAL, summary

FHIR = {"Content-Type": "application/fhir+json"}


server = module_server("--unpaced")


@pytest.fixture(scope="module")
def scans(server):
    """Two finished scans, by two policies."""
    ids = {}
    with server.client("clinician") as client:
        for policy in ("scripted", "expert"):
            body = {"subject": "default", "policy": policy, "options": {"max_duration_s": 2.0}}
            ids[policy] = client.post("/scans", json=body).json()["id"]
        for scan_id in ids.values():
            wait_terminal(client, scan_id)
    return ids


def response(scan_id: str, **answers) -> dict:
    values = {"comfort": 4, "perceived-safety": 5, "efficiency": 3, "pain": 1, "acceptance": 4, **answers}
    items = [{"linkId": k, "answer": [{"valueInteger": v}]} for k, v in values.items() if v is not None]
    items.append({"linkId": "comments", "answer": [{"valueString": "cold gel"}]})
    return {"resourceType": "QuestionnaireResponse", "status": "completed", "questionnaire": CANONICAL,
            "partOf": [{"reference": f"Procedure/{scan_id}"}], "subject": {"reference": "Patient/default"},
            "item": items}  # fmt: skip


def test_a_questionnaire_response_round_trips(server, scans):
    with server.client("integration") as client:
        questionnaire = client.get("/fhir/Questionnaire/ultradp-comfort").json()
        assert questionnaire["url"] == CANONICAL and questionnaire["resourceType"] == "Questionnaire"
        assert client.get("/fhir/metadata").json()["fhirVersion"] == "4.0.1"
        sent = response(scans["scripted"])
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
    ],
)  # fmt: skip
def test_an_invalid_response_gets_an_operation_outcome_naming_the_element(server, scans, change, expression):
    with server.client("clinician") as client:
        before = client.get("/questionnaires/summary").json()
        refused = client.post("/fhir/QuestionnaireResponse", json={**response(scans["expert"]), **change}, headers=FHIR)
        assert refused.status_code == 422 and refused.headers["content-type"].startswith("application/fhir+json")
        outcome = refused.json()
        assert outcome["resourceType"] == "OperationOutcome"
        assert expression in [e for issue in outcome["issue"] for e in issue["expression"]], outcome
        assert client.get("/questionnaires/summary").json() == before  # nothing recorded
        assert client.post("/fhir/QuestionnaireResponse", content=b"{not json", headers=FHIR).status_code == 400


def test_the_summary_is_right_on_known_inputs(server, scans):
    known = {"scripted": [3, 4, 5], "expert": [2]}
    with server.client("clinician") as client:
        for policy, comforts in known.items():
            for comfort in comforts:
                sent = response(scans[policy], comfort=comfort)
                assert client.post("/fhir/QuestionnaireResponse", json=sent, headers=FHIR).status_code == 201
        document = client.get("/questionnaires/summary").json()["policies"]
        png = client.get("/questionnaires/summary", params={"format": "png"})
    # the round-trip test recorded one scripted response with comfort 4 before these
    scripted = [4, *known["scripted"]]
    assert document["scripted"]["comfort"] == pytest.approx(
        {"mean": statistics.mean(scripted), "sd": statistics.stdev(scripted), "n": len(scripted)})  # fmt: skip
    assert document["expert"]["comfort"] == {"mean": 2.0, "sd": 0.0, "n": 1}
    assert png.headers["content-type"] == "image/png" and png.content.startswith(b"\x89PNG")


def test_summary_statistics_on_known_inputs_without_a_server():
    rows = [("a", {"pain": 0, "comfort": 5}), ("a", {"pain": 4, "comfort": 3}), ("b", {"pain": 10})]
    document = summary(rows)["policies"]
    assert document["a"]["pain"] == {"mean": 2.0, "sd": pytest.approx(2.8284271), "n": 2}
    assert document["a"]["comfort"]["mean"] == 4.0 and document["b"]["comfort"] == {"mean": None, "sd": None, "n": 0}
