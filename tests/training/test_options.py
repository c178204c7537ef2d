"""worker/options.py on a small nested config: the options document, options applied by leaf name (coerced,
range-checked), JSON validation against the document, presets as diffs, and unique leaf names."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import pytest

from worker.options import apply, describe, flat, option, validate, with_changes


@dataclass(frozen=True)
class Budget:
    max_seconds: float = option(60.0, "training seconds", min=1, max=3600)
    max_steps: int = option(0, "step cap (0: none)", min=0, max=1000)


@dataclass(frozen=True)
class Eval:
    eval_from: Literal["test", "train"] = option("test", "where held-out views come from")
    export_mesh: bool = option(True, "write a mesh")
    eval_pixels: int = option(64, "pixels per view", offered=False)
    note: str = option("", "a free-form label")
    views: int = 4  # settable by name, no option metadata: never offered


@dataclass(frozen=True)
class Toy:
    preset: str = "balanced"
    seed: int = option(0, "random seed", min=0, max=2**31 - 1)
    budget: Budget = field(default_factory=Budget)
    eval: Eval = field(default_factory=Eval)


@dataclass(frozen=True)
class Clash:
    budget: Budget = field(default_factory=Budget)
    again: Budget = field(default_factory=Budget)


def test_describe_lists_the_offered_leaves_in_field_order():
    doc = describe(Toy())
    assert [o["name"] for o in doc] == ["seed", "max_seconds", "max_steps", "eval_from", "export_mesh", "note"]
    by = {o["name"]: o for o in doc}
    assert by["max_seconds"] == {"name": "max_seconds", "type": "float", "default": 60.0, "min": 1, "max": 3600,
                                 "choices": None, "help": "training seconds"}
    assert by["eval_from"]["type"] == "choice" and by["eval_from"]["choices"] == ["test", "train"]
    assert by["export_mesh"]["type"] == "bool" and by["note"]["type"] == "string"
    assert by["max_steps"]["type"] == "int"
    # the defaults shown are the instance's
    assert {o["name"]: o["default"] for o in describe(with_changes(Toy(), max_steps=7))}["max_steps"] == 7
    everything = [o["name"] for o in describe(Toy(), offered_only=False)]
    assert "eval_pixels" in everything and "views" not in everything


def test_apply_coerces_strings_and_sets_leaves_by_name():
    cfg = apply(Toy(), {"max_seconds": "30", "max_steps": "12", "export_mesh": "false", "eval_from": "train",
                        "seed": None, "views": 2, "eval_pixels": 8})
    assert cfg.budget.max_seconds == 30.0 and isinstance(cfg.budget.max_seconds, float)
    assert cfg.budget.max_steps == 12 and isinstance(cfg.budget.max_steps, int)
    assert cfg.eval.export_mesh is False and cfg.eval.eval_from == "train"
    assert cfg.seed == 0  # None: the default
    assert cfg.eval.views == 2 and cfg.eval.eval_pixels == 8  # not offered, still settable
    assert apply(Toy(), {"export_mesh": "yes"}).eval.export_mesh is True
    assert apply(Toy(), {"export_mesh": 0}).eval.export_mesh is False
    assert Toy().budget.max_seconds == 60.0  # the original is untouched


@pytest.mark.parametrize("options, message", [
    ({"max_seconds": 0}, "outside"),
    ({"max_steps": 1001}, "outside"),
    ({"seed": -1}, "outside"),
    ({"eval_from": "val"}, "not one of"),
    ({"max_steps": "many"}, "is not a int"),
    ({"max_seconds": [1]}, "is not a float"),
])
def test_apply_refuses_values_of_the_wrong_type_or_out_of_range(options, message):
    with pytest.raises(ValueError, match=message):
        apply(Toy(), options)


def test_unknown_names_are_ignored_unless_strict():
    assert apply(Toy(), {"max_size": 800, "device": "cpu"}) == Toy()
    with pytest.raises(ValueError, match="unknown option 'max_size'"):
        apply(Toy(), {"max_size": 800}, strict=True)


def test_with_changes_is_a_preset_as_a_diff():
    quick = with_changes(Toy(), preset="quick", max_seconds=10.0, eval_from="train")
    assert quick.preset == "quick" and quick.budget.max_seconds == 10.0 and quick.eval.eval_from == "train"
    assert quick.budget.max_steps == 0 and quick.eval == with_changes(Toy().eval, eval_from="train")
    with pytest.raises(KeyError):
        with_changes(Toy(), max_secs=1.0)


def test_flat_maps_leaf_names_to_values():
    f = flat(with_changes(Toy(), max_steps=3))
    assert f == {"preset": "balanced", "seed": 0, "max_seconds": 60.0, "max_steps": 3, "eval_from": "test",
                 "export_mesh": True, "eval_pixels": 64, "note": "", "views": 4}


def test_a_leaf_name_in_two_groups_is_refused():
    for use in (describe, flat, lambda c: apply(c, {"max_steps": 1}), lambda c: with_changes(c, max_steps=1)):
        with pytest.raises(ValueError, match="max_seconds"):
            use(Clash())


def test_validate_json_options_against_the_document():
    doc = describe(Toy())
    clean, errors = validate(doc, {"max_seconds": 30, "max_steps": 5, "eval_from": "train", "export_mesh": False,
                                   "note": "x", "seed": 1})
    assert errors == [] and clean["max_seconds"] == 30 and clean["eval_from"] == "train"
    clean, errors = validate(doc, {"max_seconds": 0, "max_steps": 1.5, "eval_from": "val", "export_mesh": "no",
                                   "note": 3, "seed": True, "eval_pixels": 8, "nope": 1})
    assert clean == {}
    assert sorted(e["loc"][-1] for e in errors) == sorted(
        ["max_seconds", "max_steps", "eval_from", "export_mesh", "note", "seed", "eval_pixels", "nope"])
    assert {e["msg"] for e in errors if e["loc"][-1] in ("eval_pixels", "nope")} == {"unknown option"}
