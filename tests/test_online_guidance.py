"""Guidance YAML: the shipped spec loads, malformed specs name the key path."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from selfpose.errors import InputError
from selfpose.online.guidance import guidance_from_dict, load_guidance

SHIPPED = Path(__file__).resolve().parent.parent / "data" / "guidance" / "scout_mini.yaml"


def _doc() -> dict:
    return yaml.safe_load(SHIPPED.read_text())


def test_shipped_guidance_loads_with_four_tyres_and_screws() -> None:
    spec = load_guidance(SHIPPED)
    assert spec.obj_id == 1
    tyres = [p for p in spec.parts if p.startswith("tyre_")]
    assert sorted(tyres) == ["tyre_fl", "tyre_fr", "tyre_rl", "tyre_rr"]
    table = spec.point_table()
    assert len(table.names) == len(table.part_ids) == table.points_obj.shape[0]
    assert sum(n.startswith("tyre_fl.screw_") for n in table.names) == 4
    # A part id highlights its anchor and all its points.
    assert spec.highlighted(1) == {"tyre_fl", *(f"tyre_fl.screw_{i}" for i in range(1, 5))}
    assert spec.highlighted(None) == set()


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda d: d["parts"]["tyre_fl"].__setitem__("anchor", [0.1, 0.2]), "parts.tyre_fl.anchor"),
        (lambda d: d["parts"]["tyre_fr"]["points"].__setitem__("screw_2", ["a", 0, 0]), "parts.tyre_fr.points.screw_2"),
        (lambda d: d["steps"][2].__setitem__("colour", "red"), "steps.2.colour"),
        (lambda d: d["steps"][1]["highlight"].append("tyre_xx"), "steps.1.highlight.1"),
        (lambda d: d["steps"][0]["highlight"].__setitem__(0, "tyre_fl.screw_9"), "steps.0.highlight.0"),
        (lambda d: d["steps"][0]["arrows"][0].__setitem__("end", d["steps"][0]["arrows"][0]["start"]), "steps.0.arrows.0"),
        (lambda d: d.pop("obj_id"), "obj_id"),
        (lambda d: d.__setitem__("format", "other/2"), "format"),
    ],
)
def test_malformed_guidance_names_the_key(edit, key: str, tmp_path: Path) -> None:
    doc = _doc()
    edit(doc)
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(doc))
    with pytest.raises(InputError) as err:
        load_guidance(bad)
    assert str(bad) in str(err.value)
    # The dotted key path, down to the list index where the bad value sits.
    assert re.search(rf": {re.escape(key)}(\.\d+)?: ", str(err.value)), str(err.value)


def test_not_yaml_or_not_a_mapping(tmp_path: Path) -> None:
    p = tmp_path / "g.yaml"
    p.write_text("parts: [unclosed")
    with pytest.raises(InputError, match="not valid YAML"):
        load_guidance(p)
    with pytest.raises(InputError, match="mapping"):
        guidance_from_dict(["a"], "x.yaml")
    with pytest.raises(InputError, match="not found"):
        load_guidance(tmp_path / "missing.yaml")
