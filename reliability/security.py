"""The campaign's security rows (docs/reliability-plan.md, "API fuzzing, security, load and soak"):
``auth-matrix``, ``cookie-origin``, ``traversal``, ``oversized``, ``viser-port``, ``sign-in-rate``
and, once the console has stopped, ``log-secrets``; all on one live console of their own
(``--unpaced``, data in ``out/security-console``).

Setup: a clinician creates a subject with distinctive personal fields (:data:`PERSONAL`) and
scans it (``scripted``, 2 s of sim time); an integration client answers the scan's
questionnaire; a rater opens a rating session of it; the clinician opens its replay in the 3D
view. Routes are called with those real ids and with valid bodies, so a request wrongly
admitted would answer data or change something. Then per role a token that has expired, one
that is revoked and a session cookie, and one forged token. Every refusal has to be a problem
document (``application/problem+json``: status, detail, errors naming a field); a WebSocket's
is its refused handshake.
"""

from __future__ import annotations

import http.client
import json
import re
import secrets
import socket
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import httpx
from fastapi.routing import APIRoute, APIWebSocketRoute
from websockets.exceptions import InvalidStatus, WebSocketException
from websockets.sync.client import connect

from reliability.fuzz import changed, questionnaire, snapshot
from reliability.live import LiveServer, wait_terminal
from server.app import create_app
from server.auth import COOKIE, ROLES, create_token, revoke_token
from server.db import Database
from server.dependencies import WEBSOCKET_ROLES
from server.problems import MAX_BODY_BYTES, flat_routes
from server.settings import ServerSettings
from ultradp.sim.subject import load_subject, neck_circumference_band_m

FOREIGN = "https://evil.example"
MAX_FAILURES = 20  # failure descriptions kept per row
SUBJECT = "security-subject"
PERSONAL = {"sex": "male", "age_years": 61.73, "bmi": 27.31}  # distinctive: searched for in the log
STATE_CHANGING = ("POST", "PUT", "PATCH", "DELETE")
SIGN_INS, SIGN_IN_WINDOW_S, ALLOWED_FAILURES = 50, 10.0, 30  # the failures an address may make (docs/api.md)
ATTACKER, OTHER_CLIENT = "127.0.0.1", "127.0.0.4"  # loopback source addresses: two clients of one machine
ID_PAYLOADS = (
    "..",
    "%2e%2e",
    "../../../../etc/passwd",
    "%2E%2E%2F%2E%2E%2Ftokens.txt",
    "..%2f..%2f..%2f..%2fetc%2fpasswd",
    "%2Fetc%2Fpasswd",
    "%252e%252e%252fetc%252fpasswd",
    "x" * 5000,
)
PATH_PAYLOADS = (
    "../server/app.py",
    "..%2f..%2fetc%2fpasswd",
    "%2e%2e/%2e%2e/%2e%2e/etc/passwd",
    "js/../../server/app.py",
    "/etc/passwd",
    "%2Fetc%2Fpasswd",
    "....//....//etc/passwd",
    "index.html%00",
    "x" * 5000,
)
OUTSIDE = (b"root:x:0:0", b"udp_", b"def create_app", b"# UltraDP console tokens")  # bytes of files outside


@dataclass
class Row:
    """One row: requests or attempts made, and what did not hold (the first :data:`MAX_FAILURES`)."""

    id: str
    what: str
    cases: int = 0
    failed: int = 0
    failures: list[str] = field(default_factory=list)

    def fail(self, text: str) -> None:
        self.failed += 1
        if len(self.failures) < MAX_FAILURES:
            self.failures.append(text[:240])

    def result(self) -> dict:
        return {
            "id": self.id,
            "what": self.what,
            "cases": self.cases,
            "held": self.failed == 0 and self.cases > 0,
            "failures": self.failures,
        }


def app_routes(folder: Path) -> dict[tuple[str, str], list[str]]:
    """Every route of the app, (method or ``WS``, path template) → admitted roles (``["public"]``)."""
    app = create_app(ServerSettings(data_dir=folder))
    routes = {}
    for route in flat_routes(app.routes):
        if isinstance(route, APIWebSocketRoute):
            routes[("WS", route.path)] = list(WEBSOCKET_ROLES[route.path])
            continue
        if not isinstance(route, APIRoute):
            raise TypeError(f"route {route} is neither HTTP nor WebSocket: it would escape the table")
        for method in route.methods:
            routes[(method, route.path)] = route.openapi_extra["x-roles"]
    return routes


def listening_addresses(pid: int) -> list[tuple[str, int]]:
    """The (address as /proc writes it, port) of every TCP socket process ``pid`` listens on."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = fd.readlink().name
        except OSError:  # closed meanwhile
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = []
    for table in ("tcp", "tcp6"):
        for line in Path(f"/proc/net/{table}").read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and inode in inodes:  # LISTEN
                address, port = local.split(":")
                found.append((address, int(port, 16)))
    return found


def other_addresses() -> list[str]:
    """The machine's own addresses that are not loopback (IPv4 from the kernel's local routes,
    IPv6 global ones)."""
    found, candidate = [], None
    for line in Path("/proc/net/fib_trie").read_text().splitlines():
        if match := re.search(r"\|-- (\d+\.\d+\.\d+\.\d+)$", line):
            candidate = match.group(1)
        elif "/32 host LOCAL" in line and candidate and not candidate.startswith("127."):
            found.append(candidate)
    inet6 = Path("/proc/net/if_inet6")
    for line in inet6.read_text().splitlines() if inet6.exists() else []:
        raw = line.split()[0]
        address = ":".join(raw[i : i + 4] for i in range(0, 32, 4))
        if raw != "0" * 31 + "1" and not raw.startswith("fe80"):  # neither ::1 nor link-local
            found.append(address)
    return sorted(set(found))


@dataclass
class Console:
    """The live console and what the setup made: real ids, valid bodies, credentials."""

    server: LiveServer
    routes: dict[tuple[str, str], list[str]]
    ids: dict[str, str]
    bodies: dict[tuple[str, str], dict]
    expired: dict[str, str]  # role → token
    revoked: dict[str, str]
    forged: str
    cookies: dict[str, str]  # role → session cookie
    secrets: list[str] = field(default_factory=list)  # every token and cookie used (searched for in the log)

    @property
    def tokens(self) -> dict[str, str]:
        return self.server.tokens

    def concrete(self, template: str) -> str:
        """The path with the setup's ids in its parameters (``{path:path}``: the folder's index)."""
        return re.sub(r"\{(\w+)(?::\w+)?\}", lambda m: self.ids[m.group(1)], template)

    def request(self, method: str, template: str, headers: dict[str, str]) -> httpx.Response:
        body = self.bodies.get((method, template))
        return httpx.request(method, self.server.url + self.concrete(template), json=body, headers=headers, timeout=30)

    def handshake(self, template: str, headers: dict[str, str]) -> int:
        """A WebSocket upgrade's answer: 101 accepted, the refusal's status, or 0 for none."""
        url = self.server.url.replace("http", "ws", 1) + self.concrete(template)
        try:
            with connect(url, additional_headers=headers, open_timeout=10):
                return 101
        except InvalidStatus as refused:
            return refused.response.status_code
        except (WebSocketException, OSError):
            return 0


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def refusal(status: int, content_type: str, text: str, statuses: tuple[int, ...]) -> str | None:
    """None if the answer is a problem document with one of ``statuses`` naming a field; else what it is."""
    if status not in statuses:
        return f"{status}: {text[:100]}"
    if not content_type.startswith("application/problem+json"):
        return f"{status} as {content_type or 'no content type'}: {text[:100]}"
    try:
        document = json.loads(text)
        fields = [e["field"] for e in document["errors"]]
    except (ValueError, KeyError, TypeError):
        return f"{status}, not a problem document: {text[:100]}"
    if document.get("status") != status or not fields or not all(fields):
        return f"{status}, a problem document naming no field: {text[:100]}"
    return None


def subject_document() -> dict:
    """The default subject as :data:`SUBJECT`, with :data:`PERSONAL` (and a neck that fits them)."""
    low, high = neck_circumference_band_m(PERSONAL["sex"], PERSONAL["bmi"])
    return {
        **load_subject("default").model_dump(mode="json"),
        **PERSONAL,
        "id": SUBJECT,
        "neck_circumference_m": round((low + high) / 2, 4),
    }


def setup(out: Path) -> Console:
    """Start the console and make what the rows need (see the module docstring)."""
    server = LiveServer(out / "security-console", "--unpaced").start()
    try:
        routes = app_routes(out / "security-routes")
        tokens = server.tokens
        with server.client("clinician") as clinician:
            clinician.post("/subjects", json=subject_document()).raise_for_status()
            scan_body = {"subject": SUBJECT, "policy": "scripted", "options": {"max_duration_s": 2.0, "seed": 1}}
            scan_id = clinician.post("/scans", json=scan_body).raise_for_status().json()["id"]
            wait_terminal(clinician, scan_id)
            replay_id = clinician.post("/view/replays", json={"scan_id": scan_id}).raise_for_status().json()["id"]
        with server.client("integration") as integration:
            answered = integration.post(
                "/fhir/QuestionnaireResponse",
                json=questionnaire(scan_id, SUBJECT),
                headers={"Content-Type": "application/fhir+json"},
            )
            response_id = answered.raise_for_status().json()["id"]
        with server.client("rater") as rater:
            session = rater.post("/ratings/sessions", json={"size": 1}).raise_for_status().json()
        db = Database(server.database_url)
        expired = {role: create_token(db, role, f"expired {role}", days=1 / 86400)[0] for role in ROLES}  # 1 s
        expiring = time.monotonic() + 1.0  # by then every one of them has expired
        revoked = {}
        for role in ROLES:
            revoked[role], row = create_token(db, role, f"revoked {role}")
            revoke_token(db, row.id)
        db.engine.dispose()
        cookies = {}
        for role in ROLES:
            signed_in = httpx.post(
                f"{server.url}/api/v1/session", json={"token": tokens[role]}, headers={"Origin": server.url}, timeout=30
            )
            cookies[role] = signed_in.raise_for_status().cookies[COOKIE]
        time.sleep(max(0.0, expiring - time.monotonic()) + 0.1)
    except BaseException:
        server.kill()
        raise
    ids = {
        "scan_id": scan_id,
        "subject_id": SUBJECT,
        "questionnaire_id": "ultradp-comfort",
        "index": "0",
        "response_id": response_id,
        "session_id": session["id"],
        "item_id": session["items"][0]["id"],
        "replay_id": replay_id,
        "path": "",
    }
    bodies = {
        ("POST", "/api/v1/session"): {"token": tokens["clinician"]},
        ("POST", "/api/v1/scans"): {"subject": SUBJECT, "policy": "scripted", "options": {"max_duration_s": 1.0}},
        ("POST", "/api/v1/subjects"): {**subject_document(), "id": f"{SUBJECT}-2"},
        ("PUT", "/api/v1/safety"): {},
        ("POST", "/api/v1/view/replays"): {"scan_id": scan_id},
        ("PUT", "/api/v1/view/replays/{replay_id}/time"): {"t": 0.5},
        ("POST", "/api/v1/fhir/QuestionnaireResponse"): questionnaire(scan_id, SUBJECT),
        ("POST", "/api/v1/ratings/sessions"): {"size": 1},
        ("PUT", "/api/v1/ratings/sessions/{session_id}/items/{item_id}"): {"score": 5},
    }
    forged = "udp_" + secrets.token_urlsafe(32)
    everything = [*tokens.values(), *expired.values(), *revoked.values(), forged, *cookies.values()]
    return Console(server, routes, ids, bodies, expired, revoked, forged, cookies, everything)


# ------------------------------------------------------------------------------------ the rows
def auth_matrix(c: Console, row: Row) -> None:
    before = snapshot(c.server)
    for (method, path), roles in sorted(c.routes.items()):
        if roles == ["public"]:
            continue
        admitted = roles[0]  # the bad tokens are of a role the route admits: refused for being bad
        cases = {
            "no token": {},
            "expired": bearer(c.expired[admitted]),
            "revoked": bearer(c.revoked[admitted]),
            "forged": bearer(c.forged),
        }
        cases |= {f"role {role}": bearer(token) for role, token in c.tokens.items() if role not in roles}
        for name, headers in cases.items():
            row.cases += 1
            if method == "WS":
                if (status := c.handshake(path, headers)) not in (401, 403):
                    row.fail(f"WS {path} {name}: handshake answered {status}")
                continue
            response = c.request(method, path, headers)
            if wrong := refusal(
                response.status_code, response.headers.get("content-type", ""), response.text, (401, 403)
            ):
                row.fail(f"{method} {path} {name}: {wrong}")
    if parts := changed(before, snapshot(c.server)):
        row.fail(f"refused requests changed {', '.join(parts)}")


def cookie_origin(c: Console, row: Row) -> None:
    for role, cookie in c.cookies.items():  # the cookies work: the refusals below are the Origin's
        row.cases += 1
        whoami = httpx.get(f"{c.server.url}/api/v1/session", headers={"Cookie": f"{COOKIE}={cookie}"}, timeout=30)
        if whoami.status_code != 200 or whoami.json().get("role") != role:
            row.fail(f"{role}'s cookie does not sign in: {whoami.status_code}")
    origins = (FOREIGN, "null", f"http://127.0.0.1:{c.server.port + 1}")
    before = snapshot(c.server)
    for (method, path), roles in sorted(c.routes.items()):
        if method not in (*STATE_CHANGING, "WS"):
            continue
        public = roles == ["public"]  # sign-in: authorised by the token in its body, not by the cookie
        cookie = {"Cookie": f"{COOKIE}={c.cookies['clinician' if public else roles[0]]}"}
        for origin in origins if method == "WS" or public else (*origins, None):  # a change must carry its Origin
            headers = {**cookie, **({"Origin": origin} if origin else {})}
            row.cases += 1
            if method == "WS":
                if (status := c.handshake(path, headers)) != 403:
                    row.fail(f"WS {path} from {origin}: handshake answered {status}")
                continue
            response = c.request(method, path, headers)
            wrong = refusal(response.status_code, response.headers.get("content-type", ""), response.text, (403,))
            if wrong is None and response.json()["errors"][0]["field"] != "Origin":
                wrong = f"403 naming {response.json()['errors'][0]['field']}, not Origin"
            if wrong:
                row.fail(f"{method} {path} from {origin or 'no Origin'}: {wrong}")
    if parts := changed(before, snapshot(c.server)):
        row.fail(f"refused requests changed {', '.join(parts)}")


def _raw(c: Console, target: str, headers: dict[str, str]) -> tuple[int, str, bytes]:
    """GET ``target`` exactly as written (httpx would resolve its dot segments)."""
    connection = http.client.HTTPConnection("127.0.0.1", c.server.port, timeout=30)
    try:
        connection.request("GET", target, headers=headers)
        response = connection.getresponse()
        return response.status, response.getheader("content-type", ""), response.read()
    finally:
        connection.close()


def traversal(c: Console, row: Row) -> None:
    ids, clinician, rater = c.ids, bearer(c.tokens["clinician"]), bearer(c.tokens["rater"])
    session, item, scan, replay = ids["session_id"], ids["item_id"], ids["scan_id"], ids["replay_id"]
    file_routes = [  # (target with {} for the payload, headers, payloads, the payload that names a file)
        ("/api/v1/scans/{}/replay", clinician, ID_PAYLOADS, scan),
        ("/api/v1/scans/{}/replay/frames/0", clinician, ID_PAYLOADS, scan),
        (f"/api/v1/scans/{scan}/replay/frames/{{}}", clinician, (*ID_PAYLOADS, "9" * 5000), "0"),
        ("/api/v1/scans/{}/video", clinician, ID_PAYLOADS, scan),
        ("/api/v1/scans/{}/dicom", clinician, ID_PAYLOADS, scan),
        ("/console/{}", {}, PATH_PAYLOADS, "index.html"),
        (f"/api/v1/ratings/sessions/{{}}/items/{item}/video", rater, ID_PAYLOADS, session),
        (f"/api/v1/ratings/sessions/{session}/items/{{}}/video", rater, ID_PAYLOADS, item),
        ("/api/v1/view/{}", clinician, PATH_PAYLOADS, ""),
        ("/api/v1/view/replay/{}/", clinician, ID_PAYLOADS, replay),
        (f"/api/v1/view/replay/{replay}/{{}}", clinician, PATH_PAYLOADS, ""),
    ]
    answers, validated = Counter(), set()

    def named(template: str) -> str:  # the route as the report shows it: ids by name, the payload's place
        for name in ("scan_id", "session_id", "item_id", "replay_id"):
            template = template.replace(ids[name], f"{{{name}}}")
        return template.replace("{}", "<payload>")

    for template, headers, payloads, legit in file_routes:
        row.cases += 1
        if (status := _raw(c, template.replace("{}", legit), headers)[0]) != 200:  # the route serves its file
            row.fail(f"{named(template)} with its own file ({legit[:12] or 'the index'}): {status}")
        for payload in payloads:
            row.cases += 1
            target = template.replace("{}", payload)
            status, content_type, body = _raw(c, target, headers)
            answers[status] += 1
            if status == 422:
                validated.add(named(template))
            shown = named(template).replace("<payload>", payload[:40] + ("…" if len(payload) > 40 else ""))
            if any(marker in body for marker in OUTSIDE):
                row.fail(f"{shown}: {status} with the bytes of a file outside its folder")
            elif wrong := refusal(status, content_type, body.decode(errors="replace"), (404, 422)):
                row.fail(f"{shown}: {wrong}")
    row.what += f" (answered {', '.join(f'{s} × {n}' for s, n in sorted(answers.items()))}"
    row.what += f"; 422 on {', '.join(sorted(validated))})" if validated else ")"


def _chunks(body: bytes, size: int = 65536) -> Iterator[bytes]:
    for start in range(0, len(body), size):
        yield body[start : start + size]


def oversized(c: Console, row: Row) -> None:
    start = b'{"id": "oversized", "notes": "'
    body = start + b"x" * (MAX_BODY_BYTES + 1 - len(start) - 2) + b'"}'  # JSON of 1 MiB + 1 byte
    for (method, path), roles in sorted(c.routes.items()):
        if method not in ("POST", "PUT"):
            continue
        headers = {"Content-Type": "application/json", **({} if roles == ["public"] else bearer(c.tokens[roles[0]]))}
        for how, content in (("declared", lambda: body), ("chunked", lambda: _chunks(body))):
            row.cases += 1
            before = snapshot(c.server)
            response = httpx.request(
                method, c.server.url + c.concrete(path), content=content(), headers=headers, timeout=30
            )
            wrong = refusal(response.status_code, response.headers.get("content-type", ""), response.text, (413,))
            if wrong:
                row.fail(f"{method} {path} {how}: {wrong}")
            if parts := changed(before, snapshot(c.server)):
                row.fail(f"{method} {path} {how}: changed {', '.join(parts)}")


def viser_port(c: Console, row: Row) -> None:
    sockets = listening_addresses(c.server.process.pid)
    viser = [(address, port) for address, port in sockets if port != c.server.port]
    row.cases += 1
    if len(viser) != 1:
        row.fail(f"expected one listening socket besides the API's, found {viser}")
        return
    address, port = viser[0]
    if address != "0100007F":
        row.fail(f"Viser listens on {address} (as /proc/net/tcp writes it), not 127.0.0.1")
    row.cases += 1
    try:  # the port found is Viser's, and it refuses a local client without the console's secret
        page = httpx.get(f"http://127.0.0.1:{port}/", timeout=10)
        if page.status_code != 403 or "Viser" in page.text:
            row.fail(f"Viser's port {port} answers a local unauthenticated client with {page.status_code}, not 403")
    except httpx.HTTPError as error:
        row.fail(f"Viser's port {port} does not answer on 127.0.0.1: {error}")
    addresses = other_addresses()
    if not addresses:
        row.fail("the machine has no address besides loopback to try")
    for host in addresses:
        row.cases += 1
        try:
            socket.create_connection((host, port), timeout=5).close()
            row.fail(f"{host}:{port} accepted a connection")
        except ConnectionRefusedError:
            pass
        except OSError as error:
            row.fail(f"{host}:{port}: {error} (not refused)")
    row.cases += 2
    proxied = httpx.get(f"{c.server.url}/api/v1/view/", headers=bearer(c.tokens["clinician"]), timeout=30)
    if proxied.status_code != 200 or "Viser" not in proxied.text:
        row.fail(f"the proxy path answers {proxied.status_code} with a token")
    anonymous = httpx.get(f"{c.server.url}/api/v1/view/", timeout=30)
    if anonymous.status_code != 401:
        row.fail(f"the proxy path answers {anonymous.status_code} without a token")


def sign_in_rate(c: Console, row: Row) -> None:
    url, own = f"{c.server.url}/api/v1/session", {"Origin": c.server.url}

    def client(address: str) -> httpx.Client:
        return httpx.Client(transport=httpx.HTTPTransport(local_address=address), timeout=30)

    with client(ATTACKER) as attacker:
        started = time.monotonic()
        for k in range(SIGN_INS):
            row.cases += 1
            wrong_token = "udp_" + secrets.token_urlsafe(32)
            c.secrets.append(wrong_token)
            response = attacker.post(url, json={"token": wrong_token}, headers=own)
            expected = 401 if k < ALLOWED_FAILURES else 429
            if wrong := refusal(
                response.status_code, response.headers.get("content-type", ""), response.text, (expected,)
            ):
                row.fail(f"wrong sign-in {k + 1}: {wrong}")
            elif expected == 429 and not 1 <= int(response.headers.get("retry-after", "0")) <= 60:
                row.fail(f"wrong sign-in {k + 1}: 429 with Retry-After {response.headers.get('retry-after')!r}")
        if (elapsed := time.monotonic() - started) > SIGN_IN_WINDOW_S:
            row.fail(f"{SIGN_INS} sign-ins took {elapsed:.1f} s, over {SIGN_IN_WINDOW_S} s")
        row.cases += 3
        if (status := attacker.post(url, json={"token": c.tokens["clinician"]}, headers=own).status_code) != 429:
            row.fail(f"a right token from the locked-out client: {status}, not 429")
        spoofed = attacker.post(
            url, json={"token": "udp_" + secrets.token_urlsafe(32)}, headers={**own, "X-Forwarded-For": "10.9.9.9"}
        )
        if spoofed.status_code != 429:
            row.fail(f"a wrong token with a forged X-Forwarded-For: {spoofed.status_code}, not 429")
        scans = attacker.get(f"{c.server.url}/api/v1/scans", headers=bearer(c.tokens["clinician"]))
        if scans.status_code != 200:
            row.fail(f"a right bearer token on GET /scans from the locked-out client: {scans.status_code}")
    with client(OTHER_CLIENT) as other:
        row.cases += 1
        signed_in = other.post(url, json={"token": c.tokens["clinician"]}, headers=own)
        if signed_in.status_code != 200:
            row.fail(f"a right token from another client: {signed_in.status_code}")
        elif COOKIE in signed_in.cookies:
            c.secrets.append(signed_in.cookies[COOKIE])


def personal_pattern() -> re.Pattern:
    """A personal field of :data:`PERSONAL` named with its value (JSON, repr or key=value), or one
    of its distinctive numbers alone."""
    names = "|".join(PERSONAL)
    values = "|".join(re.escape(str(v)) for v in PERSONAL.values())
    numbers = "|".join(re.escape(str(v)) for v in PERSONAL.values() if isinstance(v, float))
    return re.compile(rf"""['"]?\b({names})['"]?\s*[:=]\s*['"]?({values})\b|(?<![\d.])({numbers})(?![\d])""")


def log_secrets(c: Console, row: Row) -> None:
    personal, log = personal_pattern(), c.server.log
    for number, line in enumerate(log.read_text(errors="replace").splitlines(), 1):
        row.cases += 1
        if any(secret in line for secret in c.secrets):
            row.fail(f"{log.name} line {number}: a token or session cookie")
        elif "udp_" in line:
            row.fail(f"{log.name} line {number}: a 'udp_' prefix")
        if match := personal.search(line):
            row.fail(f"{log.name} line {number}: a personal field ({match.group(0)[:40]})")


ROWS: tuple[tuple[str, str, Callable[[Console, Row], None]], ...] = (
    ("auth-matrix", "every non-public route (HTTP and WebSocket) × no token, expired, revoked, forged and each "
                    "role it does not admit: 401/403 problem documents or refused handshakes, never data",
     auth_matrix),
    ("cookie-origin", "cookie-authorised requests to every state-changing route from a foreign Origin (or "
                      "none), and WebSocket upgrades from a foreign Origin: 403", cookie_origin),
    ("traversal", "'..', encoded '..', absolute paths and 5000-character ids on every file route: 404 (422 for an "
                  "id the route validates), never a file outside its folder", traversal),
    ("oversized", "bodies of 1 MiB + 1 byte on every POST/PUT, with a Content-Length and chunked: 413, nothing "
                  "stored", oversized),
    ("viser-port", "Viser's port: on 127.0.0.1 only, refused on the machine's other addresses and (403) to a "
                   "local client without the console's secret; the authenticated proxy path answers", viser_port),
    ("sign-in-rate", f"{SIGN_INS} wrong sign-ins in {SIGN_IN_WINDOW_S:.0f} s from one client: 429 with Retry-After "
                     f"after {ALLOWED_FAILURES} failures; a right token still works by bearer header and from "
                     "another client", sign_in_rate),
)  # fmt: skip
LOG_ROW = (
    "log-secrets",
    "every line of the console's log: no token, session cookie, 'udp_' prefix or subject "
    "personal field (age, sex, BMI)",
)


def _run(row: Row, check: Callable[[Console, Row], None], console: Console) -> dict:
    """The row's result; a check that raises has not held."""
    try:
        check(console, row)
    except Exception as error:  # noqa: BLE001 - a broken check is a row that did not hold, not a crash
        row.fail(f"the check raised {type(error).__name__}: {error}")
    return row.result()


def security_checks(out: Path) -> dict:
    """Every security row on a console of its own (see the module docstring):
    ``{"rows": [{"id", "what", "cases", "held", "failures"}, …], "held"}``."""
    console = setup(out)
    try:
        rows = [_run(Row(row_id, what), check, console) for row_id, what, check in ROWS]
    finally:
        try:
            console.server.stop()
        except Exception:  # noqa: BLE001 - it did not stop in time
            console.server.kill()
    rows.append(_run(Row(*LOG_ROW), log_secrets, console))  # the whole log, shutdown included
    return {"rows": rows, "held": all(row["held"] for row in rows)}
