"""The reliability and safety campaign (issue 12): planned faults run closed loop, each judged
against the outcome committed in docs/reliability-plan.md; ``python -m reliability`` (``make
test-reliability``) runs it and writes docs/reliability.md and docs/reliability.json."""
