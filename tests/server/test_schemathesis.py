"""Property-based conformance: schemathesis generates requests from api-spec/openapi.yaml against the real
app (SQLite file, real storage). No 5xx, and every response (status, content type, body) as the spec says."""

from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings

SPEC = Path(__file__).resolve().parents[2] / "api-spec" / "openapi.yaml"
LABELS = sorted(r.ok().label for r in schemathesis.openapi.from_path(SPEC).get_all_operations())
SKIP = {"GET /api/v1/jobs/{job_id}/events"}  # a stream: exercised by the SSE tests instead


@pytest.mark.parametrize("label", [lb for lb in LABELS if lb not in SKIP])
def test_operation_conforms_to_spec(label, app, make_token):
    schema = schemathesis.openapi.from_path(SPEC)
    schema.app = app
    op = schema.find_operation_by_label(label)
    headers = {"Authorization": f"Bearer {make_token('fuzzer', role='operator')}"}

    @given(case=op.as_strategy())
    @settings(max_examples=10, deadline=None, suppress_health_check=list(HealthCheck), database=None)
    def run(case):
        case.call_and_validate(headers=headers)

    run()
