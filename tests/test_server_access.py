"""Roles, tokens, sessions and origins (docs/api.md): every route of the app against docs/api.md's
table, on a live server, with every role and with bad credentials; no token in any log line."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from dataclasses import dataclass

import httpx
import sqlalchemy
from live_server import ROOT, LiveServer, module_server
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

from reliability.security import app_routes
from server.auth import COOKIE, ROLES, digest
from ultradp.sim.subject import load_subject

DOC = ROOT / "docs" / "api.md"


def documented_table() -> dict[tuple[str, str], tuple[set[str], bool]]:
    """docs/api.md's route × role table: (method, path) → (admitted roles, public)."""
    table = {}
    for line in DOC.read_text().splitlines():
        match = re.match(r"\| `(\w+) (\S+)` \|(.*)\|\s*$", line)
        if match:
            cells = [c.strip() for c in match.group(3).split("|")]
            roles = {role for role, cell in zip(ROLES, cells, strict=False) if cell == "✓"}
            table[(match.group(1), match.group(2))] = (roles, cells[len(ROLES)] == "yes")
    return table


server = module_server("--unpaced")


@dataclass
class Handshake:
    status_code: int


def call(server: LiveServer, method: str, path: str, headers: dict | None = None, cookies: dict | None = None):
    """The route's answer; a WebSocket route's is its handshake: 101 accepted, else the refusal."""
    if method == "WS":
        headers = {
            **(headers or {}),
            **({"Cookie": "; ".join(f"{k}={v}" for k, v in cookies.items())} if cookies else {}),
        }
        try:
            with connect(server.url.replace("http", "ws") + path, additional_headers=headers, open_timeout=10):
                return Handshake(101)
        except InvalidStatus as refused:
            return Handshake(refused.response.status_code)
    path = path.replace("{scan_id}", "no-such-scan").replace("{subject_id}", "no-such-subject")
    url = server.url + path.replace("{path:path}", "")
    body = {} if method in ("POST", "PUT") else None
    with httpx.Client(cookies=cookies, timeout=30) as client:
        return client.request(method, url, json=body, headers=headers or {})


def test_the_table_lists_every_route_of_the_app(tmp_path):
    table, routes = documented_table(), app_routes(tmp_path / "enumerate")
    assert set(table) == set(routes), f"undocumented: {set(routes) - set(table)}; stale: {set(table) - set(routes)}"
    for key, declared in routes.items():
        roles, public = table[key]
        assert public == (declared == ["public"]), key
        if not public:
            assert roles == set(declared), (key, roles, declared)


def test_every_route_admits_exactly_its_roles(server, tmp_path):
    tokens = server.tokens
    for (method, path), (roles, public) in sorted(documented_table().items()):
        anonymous = call(server, method, path)
        if public:
            assert anonymous.status_code not in (401, 403), (method, path, anonymous.text)
            continue
        if method == "WS":  # a refused handshake is a 403 whatever the reason
            assert anonymous.status_code == 403, (method, path, anonymous.status_code)
        else:
            assert anonymous.status_code == 401, (method, path, anonymous.status_code)
            assert anonymous.json()["errors"][0]["field"] == "Authorization"
        for role in ROLES:
            response = call(server, method, path, {"Authorization": f"Bearer {tokens[role]}"})
            if role in roles:
                assert response.status_code not in (401, 403), (method, path, role, response.text)
            else:
                assert response.status_code == 403, (method, path, role, response.status_code)
                if method != "WS":
                    assert response.headers["content-type"].startswith("application/problem+json")
    with server.client("admin") as admin:  # the matrix stopped the robot: release it
        assert admin.post("/robot/reset").status_code == 200


def tokens_cli(server: LiveServer, *args: str) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "ultradp.cli", "tokens", *args, "--data", str(server.data)]
    return subprocess.run(command, capture_output=True, text=True, check=True, cwd=ROOT)


def test_bad_credentials_are_refused(server):
    created = tokens_cli(server, "create", "--role", "clinician", "--days", "0.00001")
    expired, expired_id = created.stdout.strip(), created.stderr.split()[1]
    time.sleep(1.0)
    revocable = tokens_cli(server, "create", "--role", "operator")
    token_id = revocable.stderr.split()[1]
    tokens_cli(server, "revoke", token_id)
    listing = tokens_cli(server, "list").stdout
    assert token_id in listing and "revoked" in listing and "udp_" not in listing
    expired_line = next(line for line in listing.splitlines() if line.startswith(expired_id))
    assert "  expired  " in expired_line  # not called live
    cases = {
        "expired": {"Authorization": f"Bearer {expired}"},
        "revoked": {"Authorization": f"Bearer {revocable.stdout.strip()}"},
        "forged": {"Authorization": "Bearer udp_" + "A" * 43},
        "malformed": {"Authorization": "Basic dXNlcjpwYXNz"},
    }
    for name, headers in cases.items():
        response = call(server, "GET", "/api/v1/scans", headers)
        assert response.status_code == 401, name
        assert response.headers["www-authenticate"] == "Bearer"
    secret = server.tokens["clinician"]
    in_query = httpx.get(f"{server.url}/api/v1/scans", params={"token": secret, "access_token": secret})
    assert in_query.status_code == 401  # never read from a query string


def test_sessions_and_origins(server):
    secret = server.tokens["clinician"]
    own = server.url
    with httpx.Client(base_url=own) as browser:
        signed_in = browser.post("/api/v1/session", json={"token": secret}, headers={"Origin": own})
        assert signed_in.status_code == 200 and signed_in.json()["role"] == "clinician"
        set_cookie = signed_in.headers["set-cookie"].lower()
        assert "httponly" in set_cookie and "samesite=strict" in set_cookie
        cookie = browser.cookies[COOKIE]
        assert browser.get("/api/v1/scans").status_code == 200  # a navigation: no Origin needed
        assert browser.post("/api/v1/robot/stop").status_code == 403  # a state change without its Origin
        assert browser.get("/api/v1/robot").json()["stopped"] is False
        foreign = browser.post("/api/v1/robot/stop", headers={"Origin": "https://evil.example"})
        assert foreign.status_code == 403 and foreign.json()["errors"][0]["field"] == "Origin"
        assert browser.post("/api/v1/robot/stop", headers={"Origin": own}).status_code == 202
        assert browser.post("/api/v1/robot/reset", headers={"Origin": own}).status_code == 200
        assert browser.delete("/api/v1/session", headers={"Origin": own}).status_code == 204
    assert call(server, "GET", "/api/v1/scans", cookies={COOKIE: cookie}).status_code == 401  # signed out
    bearer_foreign = call(server, "GET", "/api/v1/scans", {"Authorization": f"Bearer {secret}", "Origin": "null"})
    assert bearer_foreign.status_code == 403
    bad_sign_in = httpx.post(f"{own}/api/v1/session", json={"token": "udp_nope"})
    assert bad_sign_in.status_code == 401 and bad_sign_in.json()["errors"][0]["field"] == "token"


def test_the_api_document_says_how_to_authenticate_and_what_every_error_looks_like(server):
    """Issue 29, item 9: bearer and cookie security schemes on every operation but the public
    ones; every error an operation may answer documented as the problem document the server
    sends (FHIR routes: their OperationOutcomes), never FastAPI's unused validation shape."""
    with server.client("clinician") as client:
        document = client.get("/openapi.json").json()
    assert set(document["components"]["securitySchemes"]) == {"bearer", "session"}
    assert document["components"]["securitySchemes"]["session"]["name"] == COOKIE
    assert "HTTPValidationError" not in json.dumps(document)
    for path, item in document["paths"].items():
        for method, operation in item.items():
            public = operation["x-roles"] == ["public"]
            assert operation["security"] == ([] if public else [{"bearer": []}, {"session": []}]), (method, path)
            codes = set(operation["responses"])
            assert public or {"401", "403"} <= codes, (method, path, codes)
            for code, response in operation["responses"].items():
                if code[0] in "45":
                    assert set(response["content"]) & {"application/problem+json", "application/fhir+json"}, (
                        method,
                        path,
                        code,
                    )
    refused = httpx.get(f"{server.url}/api/v1/scans")
    assert refused.status_code == 401 and refused.headers["content-type"] == "application/problem+json"


def test_every_body_is_typed_and_a_wrong_method_names_all_the_right_ones(server):
    """Issue 29, item 9: the routes that read their own bodies document them (a subject document,
    a QuestionnaireResponse), a non-JSON body is the documented 400 and a NaN a 422 naming its
    place, with nothing stored; OPTIONS, or a method a path lacks, answers 405 with every method
    the path has, also where the 3D view's pages share the path's prefix."""
    with server.client("clinician") as client:
        document = client.get("/openapi.json").json()
        for method, path in (("post", "/api/v1/subjects"), ("post", "/api/v1/fhir/QuestionnaireResponse")):
            operation = document["paths"][path][method]
            body = operation["requestBody"]
            assert body["required"] and all(media["schema"] for media in body["content"].values()), path
            assert "400" in operation["responses"], path
        subject_body = document["paths"]["/api/v1/subjects"]["post"]["requestBody"]["content"]["application/json"]
        assert subject_body["schema"] == {"$ref": "#/components/schemas/Subject"}
        assert "bifurcation_height_m" in document["components"]["schemas"]["Subject"]["properties"]
        before = client.get("/subjects").json()["items"]
        subject = {**load_subject("default").model_dump(mode="json"), "id": "typed-1"}
        document_text, bmi = json.dumps(subject), json.dumps({"bmi": subject["bmi"]})[1:-1]
        not_json = client.post("/subjects", content=b"{not json", headers={"Content-Type": "application/json"})
        assert not_json.status_code == 400 and not_json.json()["errors"][0]["field"] == "body", not_json.text
        nan = client.post(
            "/subjects",
            content=document_text.replace(bmi, '"bmi": NaN').encode(),
            headers={"Content-Type": "application/json"},
        )
        assert bmi in document_text
        assert nan.status_code == 422 and nan.json()["errors"][0]["field"] == "body.bmi", nan.text
        assert client.get("/subjects").json()["items"] == before
        for path, methods in (("/scans", "GET, POST"), ("/session", "DELETE, GET, POST"), ("/safety", "GET, PUT")):
            answer = client.options(path)
            assert answer.status_code == 405 and answer.headers["allow"] == methods, (path, answer.headers)
        wrong = client.get("/view/replays")
        assert wrong.status_code == 405 and wrong.headers["allow"] == "POST", wrong.text
        assert client.get("/view/").status_code != 405  # the 3D view's own page is still there


def test_a_browser_session_ends_on_the_server_when_idle_and_at_its_lifetime(tmp_path):
    """Issue 29, item 6: the cookie is a browser-session cookie; the server ends a session after
    its idle time without a request (here 3 s) and at its absolute lifetime (here 9 s),
    whatever the page does; a request in time keeps an idle session alive."""
    env = {"ULTRADP_SESSION_IDLE_MINUTES": "0.05", "ULTRADP_SESSION_HOURS": "0.0025"}
    live = LiveServer(tmp_path / "console", "--unpaced", env=env).start()
    try:
        own, sign_in = live.url, {"json": {"token": live.tokens["operator"]}, "headers": {"Origin": live.url}}
        with httpx.Client(base_url=own) as browser:
            signed_at = time.monotonic()
            signed_in = browser.post("/api/v1/session", **sign_in)
            assert signed_in.status_code == 200 and signed_in.json()["idle_minutes"] == 0.05
            set_cookie = signed_in.headers["set-cookie"].lower()
            assert "max-age" not in set_cookie and "expires" not in set_cookie  # gone when the browser closes
            while time.monotonic() - signed_at < 6.5:  # used every second: alive well past the 3 s idle time
                time.sleep(1.0)
                assert browser.get("/api/v1/session").status_code == 200
            time.sleep(max(0.0, signed_at + 10.0 - time.monotonic()))
            ended = browser.get("/api/v1/session")
            assert ended.status_code == 401 and "lifetime" in ended.text, ended.text
            assert browser.post("/api/v1/session", **sign_in).status_code == 200
            cookie = browser.cookies[COOKIE]
            time.sleep(4.0)  # idle past 3 s
            idle = browser.get("/api/v1/session")
            assert idle.status_code == 401 and "idle" in idle.text, idle.text
        with sqlalchemy.create_engine(f"sqlite:///{live.data / 'console.db'}").connect() as db:
            hashes = {row[0] for row in db.execute(sqlalchemy.text("SELECT cookie_hash FROM sessions"))}
        assert digest(cookie) not in hashes  # deleted on the server, not just refused
    finally:
        live.kill()


def test_no_token_in_any_log_line(server):
    """The server's log after requests carrying every role's token each way it may arrive (a
    header, a sign-in body, a query string, a session cookie), whatever else of this module ran
    on this server (pytest-xdist may run the other tests on the other worker)."""
    secrets = list(server.tokens.values())
    own = server.url
    for secret in secrets:
        assert call(server, "GET", "/api/v1/scans", {"Authorization": f"Bearer {secret}"}).status_code != 401  # read
        assert httpx.get(f"{own}/api/v1/scans", params={"token": secret, "access_token": secret}).status_code == 401
        with httpx.Client(base_url=own) as browser:
            assert browser.post("/api/v1/session", json={"token": secret}, headers={"Origin": own}).status_code == 200
            assert browser.get("/api/v1/scans").status_code != 401
            assert browser.delete("/api/v1/session", headers={"Origin": own}).status_code == 204
    log = server.log.read_text()
    assert "/api/v1/scans" in log
    for secret in secrets:
        assert secret not in log
    assert "udp_" not in log and "access_token=" not in log


def test_answers_that_may_carry_patient_data_are_never_cached(server):
    """Every API answer, refused ones included, says ``no-store``; the public health check and the
    console's own files do not need to."""
    clinician = {"Authorization": f"Bearer {server.tokens['clinician']}"}
    for path, headers in (("/api/v1/scans", clinician), ("/api/v1/subjects", clinician), ("/api/v1/scans", {})):
        response = call(server, "GET", path, headers)
        assert response.headers.get("cache-control") == "no-store", (path, response.status_code)
    assert "no-store" not in call(server, "GET", "/healthz", {}).headers.get("cache-control", "")
