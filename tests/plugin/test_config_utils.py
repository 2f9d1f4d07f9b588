"""YAML/override → dataclass loading: every error names the field or file."""
from dataclasses import dataclass, field
from typing import Literal

import pytest

from tagavlm_plugin.config_utils import ConfigError, apply_overrides, from_dict, load_config, to_dict


@dataclass
class Inner:
    layout: Literal["interleaved", "images_first"] = "interleaved"
    weight: float = 1.0

    def __post_init__(self):
        if self.weight < 0:
            raise ValueError(f"weight must be >= 0, got {self.weight}")


@dataclass
class Outer:
    name: str = "x"
    steps: int = 3
    flag: bool = False
    tags: list[str] = field(default_factory=list)
    inner: Inner = field(default_factory=Inner)
    maybe: int | None = None


def test_round_trip_and_defaults():
    cfg = from_dict(Outer, {"steps": 5, "inner": {"layout": "images_first"}, "tags": ["a"]})
    assert cfg.steps == 5 and cfg.inner.layout == "images_first" and cfg.tags == ["a"]
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_int_accepted_for_float_and_integral_float_for_int():
    cfg = from_dict(Outer, {"steps": 4.0, "inner": {"weight": 2}})
    assert cfg.steps == 4 and isinstance(cfg.inner.weight, float)


def test_exponent_without_a_dot_is_a_number_for_float_fields():
    """PyYAML (YAML 1.1) reads ``2e-5`` as a string: ``--set optim.lr=2e-5`` must still mean 2e-5."""
    cfg = from_dict(Outer, apply_overrides({}, ["inner.weight=2e-5"]))
    assert cfg.inner.weight == 2e-5
    assert from_dict(Outer, {"inner": {"weight": "1E3"}}).inner.weight == 1000.0
    with pytest.raises(ConfigError, match="inner.weight: expected a number"):
        from_dict(Outer, {"inner": {"weight": "lots"}})
    with pytest.raises(ConfigError, match="name: expected a string"):  # only float fields take the reading
        from_dict(Outer, {"name": 2e-5})


@pytest.mark.parametrize(
    "data, message",
    [
        ({"stepz": 1}, "unknown config key stepz"),
        ({"inner": {"layot": "x"}}, "unknown config key inner.layot"),
        ({"inner": {"layout": "sideways"}}, "inner.layout: 'sideways' is not one of"),
        ({"steps": "many"}, "steps: expected an integer"),
        ({"flag": "yes"}, "flag: expected true/false"),
        ({"tags": "a"}, "tags: expected a list"),
        ({"tags": [1]}, "tags[0]: expected a string"),
        ({"inner": {"weight": -1}}, "weight must be >= 0"),
        ({"inner": 3}, "inner: expected a mapping"),
    ],
)
def test_errors_name_the_field(data, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        from_dict(Outer, data)


def test_overrides_parse_yaml_values_and_nest():
    data = apply_overrides({"inner": {"weight": 1.0}}, ["inner.weight=2.5", "flag=true", "tags=[a, b]", "maybe=null"])
    cfg = from_dict(Outer, data)
    assert cfg.inner.weight == 2.5 and cfg.flag is True and cfg.tags == ["a", "b"] and cfg.maybe is None


def test_override_errors():
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides({}, ["steps"])
    with pytest.raises(ConfigError, match="name is not a section"):
        apply_overrides({"name": "x"}, ["name.sub=1"])


def test_load_config_file_errors_name_the_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(Outer, tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(Outer, bad)
    wrong = tmp_path / "wrong.yaml"
    wrong.write_text("inner:\n  layout: nope\n")
    with pytest.raises(ConfigError, match=r"wrong\.yaml: inner\.layout"):
        load_config(Outer, wrong)


def test_load_config_precedence(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("steps: 7\nname: file\n")
    cfg = load_config(Outer, p, ["steps=9"], base={"name": "flag"})
    assert cfg.steps == 9 and cfg.name == "flag"
