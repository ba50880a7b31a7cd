"""The comfort questionnaire in FHIR R4: the Questionnaire, validated QuestionnaireResponses and
OperationOutcomes that name the offending element.

The paper asked each volunteer after a scan about comfort, perceived safety, efficiency, pain
and overall acceptance. Here the questionnaire is one FHIR ``Questionnaire``
(:data:`QUESTIONNAIRE`); an answer is a ``QuestionnaireResponse`` whose ``partOf`` names the
scan (``Procedure/<scan id>``) and whose ``subject`` names its subject (``Patient/<id>``).
Every fault becomes an ``OperationOutcome`` issue whose ``expression`` is the FHIRPath of the
element (``QuestionnaireResponse.item[2].answer[0].valueInteger``). A response is first parsed
as strict JSON (no NaN or Infinity, which are neither JSON nor FHIR decimals), then validated
whole against the FHIR models of ``fhir.resources`` (R4B: its QuestionnaireResponse is R4's,
unchanged; unknown elements, a malformed ``authored``, two ``value[x]`` are refused), then
against this questionnaire.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fhir.resources.R4B.questionnaireresponse import QuestionnaireResponse
from pydantic import ValidationError

from server import strict_json
from server.stats import describe

CANONICAL = "https://ultradp.invalid/fhir/Questionnaire/ultradp-comfort"
MEDIA_TYPE = "application/fhir+json"
ACCEPTED_STATUSES = ("completed", "amended")

# linkId → (question, lowest, highest); integers, all required
SCALES: dict[str, tuple[str, int, int]] = {
    "comfort": ("How comfortable was the scan? (1 very uncomfortable … 5 very comfortable)", 1, 5),
    "perceived-safety": ("How safe did you feel during the scan? (1 not at all … 5 completely)", 1, 5),
    "efficiency": ("How efficient did the scan seem? (1 very slow … 5 very quick)", 1, 5),
    "pain": ("How much pain did you feel? (0 none … 10 the worst imaginable)", 0, 10),
    "acceptance": ("Would you accept a robotic scan again? (1 never … 5 certainly)", 1, 5),
}
FREE_TEXT = "comments"


def _bounds(low: int, high: int) -> list[dict[str, Any]]:
    return [
        {"url": "http://hl7.org/fhir/StructureDefinition/minValue", "valueInteger": low},
        {"url": "http://hl7.org/fhir/StructureDefinition/maxValue", "valueInteger": high},
    ]


QUESTIONNAIRE: dict[str, Any] = {
    "resourceType": "Questionnaire",
    "id": "ultradp-comfort",
    "url": CANONICAL,
    "version": "1",
    "name": "UltraDPComfort",
    "title": "Comfort after a robotic carotid ultrasound scan",
    "status": "active",
    "subjectType": ["Patient"],
    "item": [
        *(
            {"linkId": link, "text": text, "type": "integer", "required": True, "extension": _bounds(low, high)}
            for link, (text, low, high) in SCALES.items()
        ),
        {"linkId": FREE_TEXT, "text": "Anything else you would like to tell us?", "type": "text", "required": False},
    ],
}

CAPABILITY_STATEMENT: dict[str, Any] = {
    "resourceType": "CapabilityStatement",
    "status": "active",
    "date": "2026-12-15",
    "kind": "instance",
    "fhirVersion": "4.0.1",
    "format": [MEDIA_TYPE],
    "software": {"name": "UltraDP console"},
    "rest": [
        {
            "mode": "server",
            "resource": [
                {"type": "Questionnaire", "interaction": [{"code": "read"}]},
                {"type": "QuestionnaireResponse", "interaction": [{"code": "read"}, {"code": "create"}]},
            ],
        }
    ],
}


_REFERENCE = {"type": "object", "required": ["reference"], "properties": {"reference": {"type": "string"}}}
_ANSWER = {
    "type": "object",
    "minProperties": 1,
    "maxProperties": 1,
    "properties": {"valueInteger": {"type": "integer"}, "valueString": {"type": "string"}},
    "additionalProperties": False,
}
# What POST /fhir/QuestionnaireResponse takes, as the OpenAPI document describes it: the R4
# resource's elements (the ones this questionnaire uses typed; the rest, validated by the R4B
# model, loosely), and what this server requires of them. Which scan and subject a response may
# name, and the answers' ranges, are checked against the database and the questionnaire.
RESPONSE_SCHEMA: dict[str, Any] = {
    "type": "object",
    "description": "A FHIR R4 QuestionnaireResponse to ultradp-comfort about one finished scan",
    "required": ["resourceType", "status", "questionnaire", "partOf", "subject", "item"],
    "additionalProperties": False,
    "patternProperties": {"^_[a-zA-Z]+$": {"type": "object", "description": "a primitive element's extensions"}},
    "properties": {
        "resourceType": {"const": "QuestionnaireResponse"},
        "status": {"enum": list(ACCEPTED_STATUSES)},
        "questionnaire": {"type": "string", "description": f"{CANONICAL} (optionally |<version>)"},
        "partOf": {"type": "array", "minItems": 1, "items": _REFERENCE, "description": "[Procedure/<scan id>]"},
        "subject": {**_REFERENCE, "description": "Patient/<the scanned subject's id>"},
        "authored": {"type": "string", "description": "FHIR dateTime"},
        "item": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["linkId"],
                "properties": {
                    "linkId": {"enum": [*SCALES, FREE_TEXT]},
                    "answer": {"type": "array", "maxItems": 1, "items": _ANSWER},
                },
            },
        },
        **{
            element: {"type": kind}
            for element, kind in {
                "id": "string",
                "meta": "object",
                "implicitRules": "string",
                "language": "string",
                "text": "object",
                "contained": "array",
                "extension": "array",
                "modifierExtension": "array",
                "identifier": "object",
                "basedOn": "array",
                "encounter": "object",
                "author": "object",
                "source": "object",
            }.items()
        },
    },
}
OPERATION_OUTCOME_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["resourceType", "issue"],
    "properties": {
        "resourceType": {"const": "OperationOutcome"},
        "issue": {
            "type": "array",
            "items": {
                "type": "object",
                "required": ["severity", "code", "diagnostics", "expression"],
                "properties": {
                    "severity": {"type": "string"},
                    "code": {"type": "string"},
                    "diagnostics": {"type": "string"},
                    "expression": {"type": "array", "items": {"type": "string", "description": "FHIRPath"}},
                },
            },
        },
    },
}


class FhirInvalid(Exception):
    """A resource that does not validate: its OperationOutcome issues."""

    def __init__(self, issues: list[dict[str, Any]], status: int = 422):
        super().__init__("; ".join(i["diagnostics"] for i in issues))
        self.issues, self.status = issues, status


def issue(expression: str, diagnostics: str, code: str = "value") -> dict[str, Any]:
    return {"severity": "error", "code": code, "diagnostics": diagnostics, "expression": [expression]}


def operation_outcome(issues: list[dict[str, Any]]) -> dict[str, Any]:
    return {"resourceType": "OperationOutcome", "issue": issues}


def parse_response(body: bytes) -> Any:
    """The request body as strict JSON (:mod:`server.strict_json`); :class:`FhirInvalid` (400 for
    text that is not JSON, 422 naming the element for a NaN or an infinity anywhere in it)."""
    try:
        return strict_json.loads(body, "QuestionnaireResponse")
    except strict_json.NotJson:
        raise FhirInvalid([issue("QuestionnaireResponse", "the body is not JSON", "structure")], 400) from None
    except strict_json.NotANumber as constants:
        raise FhirInvalid(
            [
                issue(where, f"{text} is not a number in JSON or FHIR (decimals are finite)", "value")
                for where, text in constants.faults
            ]
        ) from None


def _fhir_path(location: tuple) -> str:
    """A pydantic error location in the FHIR model as FHIRPath (``item[0].answer[0]``)."""
    path = "QuestionnaireResponse"
    for part in location:
        if isinstance(part, int):
            path += f"[{part}]"
        elif part != "resource_type":
            path += f".{part}"
        else:
            path += ".resourceType"
    return path


def validate_response(resource: Any, scan_subject: Callable[[str], str | None]) -> tuple[str, dict[str, Any]]:
    """The scan id and the answers of a QuestionnaireResponse (``{linkId: value}``), or
    :class:`FhirInvalid` with one issue per fault. ``scan_subject(scan_id)`` is the subject id
    of a finished scan, None if there is none."""
    if not isinstance(resource, dict):
        raise FhirInvalid([issue("QuestionnaireResponse", "the body must be a JSON object", "structure")], 400)
    issues: list[dict[str, Any]] = []
    if resource.get("resourceType") != "QuestionnaireResponse":
        issues.append(
            issue(
                "QuestionnaireResponse.resourceType",
                f"resourceType must be QuestionnaireResponse, not {resource.get('resourceType')!r}",
                "invalid",
            )
        )
        raise FhirInvalid(issues)
    try:
        QuestionnaireResponse.model_validate(resource)
    except ValidationError as error:
        raise FhirInvalid(
            [issue(_fhir_path(e["loc"]), f"not valid FHIR R4: {e['msg']}", "structure") for e in error.errors()]
        ) from None
    if resource.get("status") not in ACCEPTED_STATUSES:
        detail = f"status must be one of {', '.join(ACCEPTED_STATUSES)}, not {resource.get('status')!r}"
        issues.append(issue("QuestionnaireResponse.status", detail))
    if str(resource.get("questionnaire", "")).split("|")[0] != CANONICAL:
        issues.append(issue("QuestionnaireResponse.questionnaire", f"questionnaire must be {CANONICAL}"))
    scan_id = _scan_reference(resource, scan_subject, issues)
    answers = _answers(resource.get("item"), issues)
    if issues:
        raise FhirInvalid(issues)
    return scan_id, answers


def _scan_reference(resource: dict, scan_subject: Callable[[str], str | None], issues: list) -> str:
    part_of = resource.get("partOf")
    reference = (
        part_of[0].get("reference") if isinstance(part_of, list) and part_of and isinstance(part_of[0], dict) else None
    )
    if not isinstance(reference, str) or not reference.startswith("Procedure/"):
        issues.append(
            issue(
                "QuestionnaireResponse.partOf[0].reference",
                "partOf must reference the scan as Procedure/<scan id>",
                "required",
            )
        )
        return ""
    scan_id = reference.removeprefix("Procedure/")
    subject = scan_subject(scan_id[:64])
    if subject is None:
        issues.append(
            issue("QuestionnaireResponse.partOf[0].reference", f"no finished scan {scan_id[:64]!r}", "not-found")
        )
        return scan_id
    named = (resource.get("subject") or {}).get("reference") if isinstance(resource.get("subject"), dict) else None
    if named != f"Patient/{subject}":
        issues.append(
            issue(
                "QuestionnaireResponse.subject.reference",
                f"subject must be Patient/{subject}, the scanned subject, not {named!r}",
            )
        )
    return scan_id


def _answers(items: Any, issues: list) -> dict[str, Any]:
    if not isinstance(items, list):
        issues.append(issue("QuestionnaireResponse.item", "item must be a list of answered items", "required"))
        return {}
    answers: dict[str, Any] = {}
    seen: set[str] = set()
    for i, item in enumerate(items):
        where = f"QuestionnaireResponse.item[{i}]"
        link = item.get("linkId") if isinstance(item, dict) else None
        if link not in SCALES and link != FREE_TEXT:
            issues.append(
                issue(
                    f"{where}.linkId",
                    f"unknown linkId {link!r}; the questionnaire asks {', '.join([*SCALES, FREE_TEXT])}",
                    "invalid",
                )
            )
            continue
        if link in seen:
            issues.append(issue(f"{where}.linkId", f"{link!r} is answered twice", "invalid"))
            continue
        seen.add(link)
        answer = item.get("answer")
        if not isinstance(answer, list) or len(answer) != 1 or not isinstance(answer[0], dict):
            issues.append(issue(f"{where}.answer", f"{link!r} takes exactly one answer", "structure"))
            continue
        if link == FREE_TEXT:
            value = answer[0].get("valueString")
            if not isinstance(value, str) or len(value) > 4000:
                issues.append(issue(f"{where}.answer[0].valueString", "comments must be a string of ≤ 4000 characters"))
                continue
        else:
            _, low, high = SCALES[link]
            value = answer[0].get("valueInteger")
            if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
                issues.append(
                    issue(
                        f"{where}.answer[0].valueInteger",
                        f"{link!r} must be an integer from {low} to {high}, not {value!r}",
                    )
                )
                continue
        answers[link] = value
    for link in SCALES:
        if link not in seen:
            issues.append(issue("QuestionnaireResponse.item", f"the required item {link!r} is unanswered", "required"))
    return answers


def summary(rows: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    """Per policy and scale: mean, spread (sample standard deviation; 0 for one answer) and n,
    from ``(policy, answers)`` pairs, one per scan."""
    by_policy: dict[str, dict[str, list[int]]] = {}
    for policy, answers in rows:
        scales = by_policy.setdefault(policy, {link: [] for link in SCALES})
        for link in SCALES:
            if link in answers:
                scales[link].append(answers[link])
    out: dict[str, Any] = {}
    for policy, scales in sorted(by_policy.items()):
        out[policy] = {}
        for link, values in scales.items():
            out[policy][link] = describe(values)
    return {"scales": {link: {"low": low, "high": high} for link, (_, low, high) in SCALES.items()}, "policies": out}


def summary_png(document: dict[str, Any]) -> bytes:
    """The summary as the paper's figure: per scale, a bar per policy (mean ± sd, n in the legend)."""
    import io

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    policies = list(document["policies"])
    scales = list(SCALES)
    figure, axis = plt.subplots(figsize=(8, 3.5), dpi=100)
    width = 0.8 / max(len(policies), 1)
    for k, policy in enumerate(policies):
        stats = [document["policies"][policy][s] for s in scales]
        means = [s["mean"] if s["mean"] is not None else 0.0 for s in stats]
        spreads = [s["sd"] or 0.0 for s in stats]
        n = max(s["n"] for s in stats)
        axis.bar(np.arange(len(scales)) + k * width, means, width, yerr=spreads, capsize=3, label=f"{policy} (n={n})")
    axis.set_xticks(np.arange(len(scales)) + width * (len(policies) - 1) / 2, scales)
    axis.set_ylabel("answer (mean ± sd)")
    axis.set_title("Comfort questionnaire by policy")
    axis.legend(fontsize=8)
    figure.tight_layout()
    out = io.BytesIO()
    figure.savefig(out, format="png")
    plt.close(figure)
    return out.getvalue()
