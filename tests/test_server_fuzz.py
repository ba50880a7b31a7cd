"""schemathesis against the console's own OpenAPI document, on a live server (a bounded run):
no 500, every 4xx a problem document naming the field, no state changed by a rejected request;
and a few random create subject → scan → questionnaire sequences judged alike (reliability.fuzz)."""

from __future__ import annotations

import pytest
from live_server import LiveServer
from schemathesis import GenerationMode

from reliability.fuzz import api_schema, check, fuzz_operations, stateful

EXAMPLES = 15  # per operation and generation mode: a bounded run for `make test`
SEQUENCES = 2


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    server = LiveServer(tmp_path_factory.mktemp("console"), "--unpaced").start()
    yield server
    server.kill()


@pytest.fixture(scope="module")
def schema(live):
    return api_schema(live)


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_the_api_never_fails_and_rejections_change_nothing(schema, live, mode):
    def held(case):
        findings = check(case, live)
        assert not findings, findings

    fuzzed, operations = fuzz_operations(schema, mode, EXAMPLES, held)
    assert operations >= 15
    assert fuzzed >= (operations if mode == GenerationMode.POSITIVE else 8), fuzzed


def test_random_sequences_are_answered_as_planned(live):
    row = stateful(live, SEQUENCES, seed=7)
    assert row["held"], row["failures"]
    assert row["sequences"] == SEQUENCES and row["cases"] >= 8 * SEQUENCES, row
