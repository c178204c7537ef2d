"""The OpenAPI file is the contract: the app's routes, methods and response codes must match it."""

from pathlib import Path

import yaml
from openapi_spec_validator import validate

SPEC = Path(__file__).resolve().parents[2] / "api-spec" / "openapi.yaml"


def load_spec() -> dict:
    return yaml.safe_load(SPEC.read_text())


def test_spec_is_valid_openapi():
    validate(load_spec())


def served_openapi(client) -> dict:
    r = client.get("/api/openapi.json")
    assert r.status_code == 200
    return r.json()


def test_routes_methods_and_codes_match_the_spec(client):
    spec = load_spec()["paths"]
    served = served_openapi(client)["paths"]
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


# -------------------------------------------------------------------- the generated document vs the contract

METHODS = ("get", "post", "put", "delete", "patch")


def _resolve(schema: dict, doc: dict) -> dict:
    while "$ref" in schema:
        name = schema["$ref"].removeprefix("#/components/schemas/")
        schema = doc["components"]["schemas"][name]
    return schema


def _merge(a: dict, b: dict) -> dict:
    """The shape of a value that may be either (anyOf, oneOf) or both (allOf)."""
    out = {"types": a["types"] | b["types"], "required": a["required"] | b["required"],
           "properties": {**a["properties"], **b["properties"]}, "enum": a["enum"] | b["enum"]}
    for key in ("items", "additional"):
        out[key] = a.get(key) or b.get(key)
    return out


def shape(schema: dict, doc: dict) -> dict:
    """What a schema says about a value, written alike whether pydantic or a person wrote it: its JSON
    types (an integer counts as a number where numbers are allowed), enum, properties with their shapes,
    required names, array items and additionalProperties' shape. `$ref`s are followed; anyOf/oneOf/allOf
    branches are merged; titles, descriptions, formats, defaults and ranges are left out."""
    s = _resolve(schema, doc)
    t = s.get("type", [])
    out = {"types": set([t] if isinstance(t, str) else t), "required": set(s.get("required", [])),
           "properties": {k: shape(v, doc) for k, v in s.get("properties", {}).items()},
           "enum": set(s.get("enum", [])), "items": shape(s["items"], doc) if "items" in s else None,
           "additional": shape(s["additionalProperties"], doc) if isinstance(s.get("additionalProperties"), dict)
           and s["additionalProperties"] else None}
    if out["properties"]:
        out["types"].add("object")
    for branch in s.get("anyOf", []) + s.get("oneOf", []) + s.get("allOf", []):
        out = _merge(out, shape(branch, doc))
    if "number" in out["types"]:
        out["types"].discard("integer")
    return out


def differences(a: dict | None, b: dict | None, where: str) -> list[str]:
    """Where the contract's shape `a` and the served shape `b` disagree."""
    if a is None or b is None:
        return [] if a is b else [f"{where}: {'spec' if a is None else 'app'} says nothing"]
    out = [f"{where}: {k} spec {sorted(a[k])} vs app {sorted(b[k])}" for k in ("types", "enum", "required")
           if a[k] != b[k]]
    names = set(a["properties"]) | set(b["properties"])
    if set(a["properties"]) != set(b["properties"]):
        out.append(f"{where}: properties spec {sorted(a['properties'])} vs app {sorted(b['properties'])}")
    for name in sorted(names & set(a["properties"]) & set(b["properties"])):
        out += differences(a["properties"][name], b["properties"][name], f"{where}.{name}")
    out += differences(a["items"], b["items"], f"{where}[]")
    if a["additional"] is not None:  # an open object (additionalProperties: true or left out) may name none
        out += differences(a["additional"], b["additional"], f"{where}{{*}}")
    return out


def _operations(doc: dict):
    for path, item in doc["paths"].items():
        for method in METHODS:
            if method in item:
                yield path, method, item[method], item.get("parameters", [])


def _parameters(op: dict, shared: list, doc: dict) -> dict:
    """(name, in) -> (required, shape); a parameter left out is absent, never null, so FastAPI's `null` branch
    of an optional parameter does not count."""
    out = {}
    for p in (_resolve_param(p, doc) for p in shared + op.get("parameters", [])):
        s = shape(p.get("schema", {}), doc)
        s["types"].discard("null")
        out[(p["name"].lower(), p["in"])] = (bool(p.get("required")), s)
    return out


def _resolve_param(p: dict, doc: dict) -> dict:
    if "$ref" in p:
        return doc["components"]["parameters"][p["$ref"].rsplit("/", 1)[1]]
    return p


def _success_bodies(op: dict, doc: dict) -> dict:
    return {(code, media): shape(c.get("schema", {}), doc) for code, r in op["responses"].items()
            if code.startswith("2") for media, c in r.get("content", {}).items()}


def test_generated_openapi_agrees_with_the_contract(client):
    """FastAPI's document of the served routes (response models, parameters, operation ids, tags) says what
    api-spec/openapi.yaml says, so a model or route that drifts from the contract fails here."""
    spec, served = load_spec(), served_openapi(client)
    problems = []
    for path, method, op, shared in _operations(spec):
        mine = served["paths"][path][method]
        label = f"{method.upper()} {path}"
        if mine.get("operationId") != op.get("operationId"):
            problems.append(f"{label}: operationId spec {op.get('operationId')} vs app {mine.get('operationId')}")
        if set(mine.get("tags", [])) != set(op.get("tags", [])):
            problems.append(f"{label}: tags spec {op.get('tags')} vs app {mine.get('tags')}")
        want, got = _parameters(op, shared, spec), _parameters(mine, [], served)
        if set(want) != set(got):
            problems.append(f"{label}: parameters spec {sorted(want)} vs app {sorted(got)}")
        for key in set(want) & set(got):
            if want[key][0] != got[key][0]:
                problems.append(f"{label}: parameter {key} required spec {want[key][0]} vs app {got[key][0]}")
            problems += differences(want[key][1], got[key][1], f"{label} parameter {key[0]}")
        want, got = _success_bodies(op, spec), _success_bodies(mine, served)
        if set(want) != set(got):
            problems.append(f"{label}: success responses spec {sorted(want)} vs app {sorted(got)}")
        for key in sorted(set(want) & set(got)):
            problems += differences(want[key], got[key], f"{label} {key[0]} {key[1]}")
    assert not problems, "\n".join(problems)
