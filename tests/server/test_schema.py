"""A schema-driven pass: schemathesis generates requests from the live ``/openapi.json``.

Valid and invalid (negative mode) inputs for every operation, emergency and take-off included
(they fly the simulated drone, which is fine). No input may give a 5xx, and every answer the
schema describes must match it. schemathesis's pytest plugin does not run on pytest 9, so the
operations' hypothesis strategies are driven directly.
"""

from __future__ import annotations

import httpx
import schemathesis
from hypothesis import HealthCheck, given, settings
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error, response_schema_conformance

from gcs.eval.station import ServeProcess

OPERATIONS = {"GET /api/status", "GET /api/config/laser", "PUT /api/config/laser", "POST /api/mode",
              "POST /api/camera", "POST /api/commands/move"} | {
    f"POST /api/commands/{name}" for name in ("takeoff", "land", "emergency", "hover", "flat_trim")}
EXAMPLES = 15  # per operation and mode; operations without inputs have one: 127 requests in all


def _fuzz(operation, mode: GenerationMode, base_url: str) -> int:
    """Run ``EXAMPLES`` generated cases of one operation; how many were sent."""
    sent = []

    @given(case=operation.as_strategy(generation_mode=mode))
    @settings(max_examples=EXAMPLES, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    def run(case) -> None:
        case.call_and_validate(base_url=base_url, checks=[not_a_server_error, response_schema_conformance],
                               timeout=10)
        sent.append(case)

    run()
    return len(sent)


def test_no_generated_input_gives_a_server_error(station: ServeProcess):
    schema = schemathesis.openapi.from_url(f"{station.base_url}/openapi.json")
    operations = {op.label: op for op in (result.ok() for result in schema.get_all_operations())}
    assert OPERATIONS <= set(operations)
    sent = {}
    for label in sorted(OPERATIONS):
        operation = operations[label]
        # without a body there is nothing to get wrong: negative mode cannot generate anything
        modes = list(GenerationMode) if len(operation.body) else [GenerationMode.POSITIVE]
        for mode in modes:
            sent[label, mode] = _fuzz(operation, mode, station.base_url)
    assert len(sent) == len(OPERATIONS) + 4, sent  # move, mode, camera and the laser have bodies
    assert all(count > 0 for count in sent.values()), sent
    assert httpx.get(f"{station.base_url}/api/status").json()["link"]["connected"] is True
    assert station.process.poll() is None
    # the shared station left as found: generated bodies may have engaged the autopilot
    httpx.post(f"{station.base_url}/api/mode", json={"mode": "manual"})
    httpx.post(f"{station.base_url}/api/commands/land")
