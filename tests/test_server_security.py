"""Sign-in is rate-limited per client address (issue 12's security items): ten failures in a
minute lock the address out with 429 and Retry-After, even for a right token, until the oldest
failure ages out; other addresses are not affected."""

from __future__ import annotations

import pytest
from live_server import module_server

from server.auth import SignInLimiter, TooManyAttempts

server = module_server("--unpaced")


def test_failed_sign_ins_lock_the_address_out_with_429(server):
    with server.client() as browser:
        origin = {"Origin": server.url}
        for _ in range(10):
            wrong = browser.post("/session", json={"token": "udp_wrong"}, headers=origin)
            assert wrong.status_code == 401
        locked = browser.post("/session", json={"token": server.tokens["clinician"]}, headers=origin)
        assert locked.status_code == 429 and locked.json()["errors"][0]["field"] == "body.token"
        assert 1 <= int(locked.headers["Retry-After"]) <= 60
        assert server.tokens["clinician"] not in locked.text
        # uvicorn believed a loopback client's X-Forwarded-For: a new claimed address, a fresh count.
        forwarded = browser.post("/session", json={"token": "udp_wrong"}, headers={**origin,
                                 "X-Forwarded-For": "10.9.9.9"})  # fmt: skip
        assert forwarded.status_code == 429
    assert "10.9.9.9" not in server.log.read_text()  # nor does the access log take the claim
    with server.client("clinician") as client:  # bearer tokens on other routes are not locked out
        assert client.get("/scans").status_code == 200


def test_the_limiter_counts_per_address_within_its_window():
    now = [0.0]
    limiter = SignInLimiter(failures=3, window_s=60.0, clock=lambda: now[0])
    for _ in range(3):
        limiter.check("10.0.0.1")
        limiter.failed("10.0.0.1")
    with pytest.raises(TooManyAttempts) as refused:
        limiter.check("10.0.0.1")
    assert refused.value.retry_after_s == 60
    limiter.check("10.0.0.2")  # another address signs in freely
    now[0] = 30.0
    with pytest.raises(TooManyAttempts) as refused:
        limiter.check("10.0.0.1")
    assert refused.value.retry_after_s == 30
    now[0] = 60.01  # the first failures aged out
    limiter.check("10.0.0.1")
