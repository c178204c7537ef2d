"""The OpenAPI file is the contract: the app's routes, methods and response codes must match it."""

from pathlib import Path

import yaml
from openapi_spec_validator import validate

SPEC = Path(__file__).resolve().parents[2] / "api-spec" / "openapi.yaml"


def load_spec() -> dict:
    return yaml.safe_load(SPEC.read_text())


def test_spec_is_valid_openapi():
    validate(load_spec())


def test_routes_methods_and_codes_match_the_spec(app):
    spec = load_spec()["paths"]
    served = app.openapi()["paths"]
    spec_ops = {(p, m) for p, ops in spec.items() for m in ops if m in ("get", "post", "put", "delete", "patch")}
    app_ops = {(p, m) for p, ops in served.items() for m in ops}
    assert app_ops - spec_ops == set(), "routes served but not in the spec"
    assert spec_ops - app_ops == set(), "routes in the spec but not served"
    for p, m in sorted(spec_ops):
        spec_codes = set(spec[p][m]["responses"])
        app_codes = set(served[p][m]["responses"])
        assert spec_codes == app_codes, f"{m.upper()} {p}: spec {sorted(spec_codes)} vs app {sorted(app_codes)}"


def test_every_error_response_is_problem_json():
    spec = load_spec()
    for p, ops in spec["paths"].items():
        for m, op in ops.items():
            if not isinstance(op, dict) or "responses" not in op:
                continue
            for code, resp in op["responses"].items():
                if int(code) >= 400:
                    assert resp == {"$ref": "#/components/responses/Problem"}, f"{m} {p} {code}"
