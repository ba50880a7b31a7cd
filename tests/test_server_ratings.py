"""Blinded expert rating (issue 10): sessions draw recorded scans balanced across policies under
random ids; nothing the rater receives before the session closes names the scan, its policy or
its checkpoint; closing reveals them; the summary counts closed sessions only."""

from __future__ import annotations

import io
import json
import re
from datetime import datetime

import av
import pytest
from live_server import module_server, wait_terminal

from server import ratings
from server.db import Database, RatingItemRow, RatingSessionRow, migrate
from server.manager import Conflict, NotFound
from server.stats import describe

server = module_server("--unpaced")


@pytest.fixture(scope="module")
def scans(server):
    """Two finished scans of each of two policies (one learned, with a checkpoint): id → row."""
    ids = []
    with server.client("clinician") as client:
        for policy in ("scripted", "bc", "scripted", "bc"):
            body = {"subject": "default", "policy": policy, "options": {"max_duration_s": 2.0, "seed": len(ids)}}
            ids.append(client.post("/scans", json=body).raise_for_status().json()["id"])
        return {scan_id: wait_terminal(client, scan_id) for scan_id in ids}


def _secrets(scans: dict) -> list[str]:
    """What must not reach the rater before the session closes."""
    out = set(scans)
    for scan in scans.values():
        out |= {scan["policy"], *(v for v in [scan.get("checkpoint_hash")] if v)}
    assert any(len(s) == 64 for s in out)  # bc's checkpoint hash is among them
    return sorted(out)


def _leaks(text: str, secrets: list[str]) -> list[str]:
    """The secrets that occur in ``text`` (a short policy name only as a whole word)."""
    return [s for s in secrets if (re.search(rf"\b{re.escape(s)}\b", text) if len(s) < 8 else s in text)]


def test_nothing_the_rater_receives_names_the_scan_policy_or_checkpoint(server, scans):
    secrets = _secrets(scans)
    seen: list[str] = []  # every URL, header and body the rater received
    with server.client("rater") as rater:

        def get(method: str, url: str, **kwargs):
            response = rater.request(method, url, **kwargs).raise_for_status()
            seen.extend([url, str(response.url), json.dumps(dict(response.headers))])
            if response.headers["content-type"].startswith("application/json"):
                seen.append(response.text)
            return response

        session = get("POST", "/ratings/sessions", json={"size": 4}).json()
        assert len(session["items"]) == 4 and session["state"] == "open"
        assert datetime.fromisoformat(session["created_at"]).tzinfo is not None  # the time carries its zone
        get("GET", session_url := f"/ratings/sessions/{session['id']}")
        get("GET", "/ratings/sessions")
        for item in session["items"]:
            video = get("GET", item["video"].removeprefix("/api/v1"))
            assert video.headers["content-type"] == "video/mp4"
            assert not {"etag", "last-modified", "content-disposition"} & set(video.headers)
            with av.open(io.BytesIO(video.content)) as container:
                tags = {**container.metadata, **container.streams.video[0].metadata}
                assert container.streams.video[0].codec_context.name == "h264"
                assert sum(1 for _ in container.decode(video=0)) >= 15
            assert set(tags) <= {
                "encoder",
                "major_brand",
                "minor_version",
                "compatible_brands",
                "handler_name",
                "vendor_id",
                "language",
            }, tags
            assert not [s for s in secrets if len(s) >= 8 and s.encode() in video.content]
            get("PUT", f"{session_url}/items/{item['id']}", json={"score": item["position"] + 3})
        blinded = "\n".join(seen)
        assert not _leaks(blinded, secrets), _leaks(blinded, secrets)
        assert rater.get("/ratings/summary").json()["policies"] == {}  # open sessions do not count yet

        revealed = rater.post(f"{session_url}/close").raise_for_status().json()
    assert revealed["state"] == "closed"
    behind = [item["revealed"] for item in revealed["items"]]
    assert sorted(b["scan_id"] for b in behind) == sorted(scans)
    for b in behind:
        assert b["policy"] == scans[b["scan_id"]]["policy"]
        assert b["checkpoint_hash"] == scans[b["scan_id"]].get("checkpoint_hash")
    with server.client("clinician") as clinician:
        summary = clinician.get("/ratings/summary").raise_for_status().json()["policies"]
    expected: dict[str, list[int]] = {}
    for item in revealed["items"]:
        expected.setdefault(item["revealed"]["policy"], []).append(item["position"] + 3)
    assert summary == {policy: describe(values) for policy, values in expected.items()}


def test_a_session_refuses_what_it_must(server, scans):
    with server.client("rater") as rater:
        session = rater.post("/ratings/sessions", json={"size": 2}).raise_for_status().json()
        url = f"/ratings/sessions/{session['id']}"
        item = session["items"][0]
        for body, field in (({"score": 11}, "body.score"), ({"score": -1}, "body.score"),
                            ({"score": 5, "extra": 1}, "body.extra")):  # fmt: skip
            refused = rater.put(f"{url}/items/{item['id']}", json=body)
            assert refused.status_code == 422 and refused.json()["errors"][0]["field"] == field
        assert rater.put(f"{url}/items/not-an-item", json={"score": 5}).status_code == 404
        assert rater.get("/ratings/sessions/..%2F..%2Fscans").status_code == 404
        assert rater.get(f"/ratings/sessions/{'x' * 5000}").status_code == 404
        assert rater.post("/ratings/sessions", json={"size": 0}).status_code == 422
        rater.put(f"{url}/items/{item['id']}", json={"score": 5}).raise_for_status()
        unscored = rater.post(f"{url}/close")
        assert unscored.status_code == 409 and unscored.json()["errors"][0]["field"] == "items[1].score"
        assert rater.get(url).json()["state"] == "open"  # the refused close changed nothing
        assert rater.get(f"/scans/{next(iter(scans))}/video").status_code == 403  # no named replays
    with server.client("clinician") as clinician:
        assert clinician.post("/ratings/sessions", json={"size": 2}).status_code == 403


def test_draw_balances_policies_and_uses_every_scan_once():
    pool = [(f"a{i}", "a") for i in range(10)] + [(f"b{i}", "b") for i in range(2)]
    chosen = ratings.draw(pool, 4)
    assert len(set(chosen)) == 4 and sum(c.startswith("b") for c in chosen) == 2
    assert sorted(ratings.draw(pool, 50)) == sorted(scan for scan, _ in pool)
    assert ratings.draw([], 3) == []


def test_sessions_are_private_to_their_rater_and_scores_final_once_closed(tmp_path):
    url = f"sqlite:///{tmp_path / 'r.db'}"
    migrate(url)
    db = Database(url)
    with db.session() as s:
        s.add(RatingSessionRow(id="s1", rater="rater-a"))
        for position, (policy, scan) in enumerate((("p", "x1"), ("q", "x2"))):
            s.add(RatingItemRow(id=f"i{position}", session_id="s1", position=position, scan_id=scan, policy=policy))
    with pytest.raises(NotFound):
        ratings.document(db, "s1", "rater-b")
    with pytest.raises(NotFound):
        ratings.score(db, "s1", "i0", "rater-b", 5, None)
    ratings.score(db, "s1", "i0", "rater-a", 2, None)
    ratings.score(db, "s1", "i1", "rater-a", 9, "good")
    ratings.close(db, "s1", "rater-a")
    with pytest.raises(Conflict):
        ratings.score(db, "s1", "i0", "rater-a", 10, None)
    assert ratings.summary(db)["policies"] == {
        "p": {"mean": 2.0, "sd": 0.0, "n": 1},
        "q": {"mean": 9.0, "sd": 0.0, "n": 1},
    }


def test_describe_computes_mean_sample_spread_and_n():
    assert describe([2, 4, 4, 4, 5, 5, 7, 9]) == {"mean": 5.0, "sd": pytest.approx(2.138089935), "n": 8}
    assert describe([3]) == {"mean": 3.0, "sd": 0.0, "n": 1}
    assert describe([]) == {"mean": None, "sd": None, "n": 0}
