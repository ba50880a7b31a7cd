"""schemathesis against the console's own OpenAPI document, on a live server (a bounded run):
no 500, every 4xx a problem document naming the field, no state changed by a rejected request;
and a few random create subject → scan → questionnaire sequences judged alike (reliability.fuzz).
Slow: the command of docs/api.md, schemathesis's own CLI with every check, finds nothing."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
from live_server import ROOT, LiveServer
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


@pytest.mark.slow
def test_schemathesis_with_every_check_finds_nothing_for_a_clinician_or_an_administrator(tmp_path):
    """docs/api.md's command, as a client generator's author would run it: ``--checks all``,
    ≥ 50 examples per operation, a fixed seed, every phase (examples, coverage, fuzzing,
    stateful through the document's links), with a clinician's and an administrator's token."""
    live = LiveServer(tmp_path / "console", "--unpaced", "--default-policy", "expert").start()
    try:
        for role in ("clinician", "admin"):
            run = subprocess.run(
                [
                    str(Path(sys.executable).parent / "schemathesis"),
                    "--config-file",
                    str(ROOT / "schemathesis.toml"),
                    "run",
                    f"{live.url}/api/v1/openapi.json",
                    "--header",
                    f"Authorization: Bearer {live.tokens[role]}",
                    "--checks",
                    "all",
                    "--seed",
                    "1",
                    "--max-examples",
                    "50",
                ],
                capture_output=True,
                text=True,
                timeout=1500,
                cwd=tmp_path,  # its cache folder (.schemathesis) lands there, not in the work tree
            )
            assert run.returncode == 0, f"{role}:\n{run.stdout[-8000:]}"
            assert " passed" in run.stdout and "failures" not in run.stdout.splitlines()[-1], run.stdout[-2000:]
    finally:
        live.kill()
