"""Sign-in is rate-limited per caller (issues 12 and 29): ten failures with one token in a
minute lock that token out from that address with 429 and Retry-After, thirty with any tokens
lock the address out, until the oldest failure ages out; another token's holder behind the
same address, or (with the proxy trusted) behind the same proxy, is not locked out."""

from __future__ import annotations

import secrets

import pytest
from live_server import LiveServer, module_server

from server.auth import SignInLimiter, TooManyAttempts, client_address

server = module_server("--unpaced")


def wrong_token() -> str:
    return "udp_" + secrets.token_urlsafe(32)


def test_failed_sign_ins_lock_out_the_caller_not_the_next_token_holder(server):
    with server.client() as browser:
        origin = {"Origin": server.url}
        mistyped = wrong_token()
        for _ in range(10):
            assert browser.post("/session", json={"token": mistyped}, headers=origin).status_code == 401
        locked = browser.post("/session", json={"token": mistyped}, headers=origin)
        assert locked.status_code == 429 and locked.json()["errors"][0]["field"] == "body.token"
        assert 1 <= int(locked.headers["Retry-After"]) <= 60
        right = browser.post("/session", json={"token": server.tokens["clinician"]}, headers=origin)
        assert right.status_code == 200, right.text  # another token's holder at the same address
        for _ in range(20):  # a guesser's many tokens: 30 failures from the address in all
            assert browser.post("/session", json={"token": wrong_token()}, headers=origin).status_code == 401
        guarded = browser.post("/session", json={"token": server.tokens["operator"]}, headers=origin)
        assert guarded.status_code == 429 and server.tokens["operator"] not in guarded.text
        # No proxy is trusted by default: a claimed X-Forwarded-For is no new caller.
        forwarded = browser.post(
            "/session", json={"token": wrong_token()}, headers={**origin, "X-Forwarded-For": "10.9.9.9"}
        )
        assert forwarded.status_code == 429
    assert "10.9.9.9" not in server.log.read_text()  # nor does the access log take the claim
    with server.client("clinician") as client:  # bearer tokens on other routes are not locked out
        assert client.get("/scans").status_code == 200


def test_behind_a_trusted_proxy_one_callers_failures_do_not_lock_out_another(tmp_path):
    live = LiveServer(tmp_path / "console", "--unpaced", env={"ULTRADP_TRUSTED_PROXIES": "127.0.0.1"}).start()
    try:
        with live.client() as proxy:
            origin = {"Origin": live.url}
            for _ in range(30):  # caller 10.0.0.1, through the proxy, exhausts its address's budget
                wrong = proxy.post(
                    "/session", json={"token": wrong_token()}, headers={**origin, "X-Forwarded-For": "10.0.0.1"}
                )
                assert wrong.status_code == 401
            first = {**origin, "X-Forwarded-For": "10.0.0.1"}
            assert proxy.post("/session", json={"token": live.tokens["clinician"]}, headers=first).status_code == 429
            second = {**origin, "X-Forwarded-For": "10.0.0.2"}
            assert proxy.post("/session", json={"token": live.tokens["clinician"]}, headers=second).status_code == 200
    finally:
        live.kill()


def test_the_limiter_counts_per_token_and_per_address_within_its_window():
    now = [0.0]
    limiter = SignInLimiter(per_token=3, per_address=5, window_s=60.0, clock=lambda: now[0])
    for _ in range(3):
        limiter.check("10.0.0.1", "udp_aaaaaaaa-1")
        limiter.failed("10.0.0.1", "udp_aaaaaaaa-1")
    with pytest.raises(TooManyAttempts) as refused:
        limiter.check("10.0.0.1", "udp_aaaaaaaa-2")  # the same token's first characters
    assert refused.value.retry_after_s == 60
    limiter.check("10.0.0.1", "udp_bbbbbbbb")  # another token from the address
    limiter.check("10.0.0.2", "udp_aaaaaaaa")  # the same token from another address
    for k in range(2):
        limiter.failed("10.0.0.1", f"udp_cccccc{k:02d}")
    with pytest.raises(TooManyAttempts):
        limiter.check("10.0.0.1", "udp_dddddddd")  # five failures from the address: every token
    now[0] = 30.0
    with pytest.raises(TooManyAttempts) as refused:
        limiter.check("10.0.0.1", "udp_aaaaaaaa")
    assert refused.value.retry_after_s == 30
    now[0] = 60.01  # the first failures aged out
    limiter.check("10.0.0.1", "udp_aaaaaaaa")


def test_the_caller_behind_a_proxy_is_read_only_from_trusted_hops():
    assert client_address("127.0.0.1", "10.0.0.7", []) == "127.0.0.1"  # nothing trusted: the peer
    assert client_address("192.0.2.1", "10.0.0.7", ["127.0.0.1"]) == "192.0.2.1"  # an untrusted peer's claim
    assert client_address("127.0.0.1", "10.0.0.7", ["127.0.0.1"]) == "10.0.0.7"
    # the client may prepend anything; the last hop no trusted proxy added is the caller
    assert client_address("10.1.0.2", "6.6.6.6, 10.0.0.7, 10.1.0.1", ["10.1.0.0/16"]) == "10.0.0.7"
    assert client_address("127.0.0.1", "not-an-address", ["127.0.0.1"]) == "not-an-address"
    assert client_address(None, None, []) == "?"
