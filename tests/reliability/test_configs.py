"""Fuzzed configs: eval YAML files, ``--set`` overrides and train YAML files are refused cleanly.

Every generated input is wrong by construction (a value of the wrong type or out of range, an
unknown key, a file that is not a YAML mapping, an override that is not ``key=value``), so each must
give exit 2, a ``tagavlm <cmd>: error:`` line naming the file and the field, no traceback, and no
file changed. The shipped configs are the starting points.
"""
from __future__ import annotations

import tempfile
from pathlib import Path

import yaml
from hypothesis import assume, given
from hypothesis import strategies as st

from harness_adapters.builtin.evaluate import EvalConfig
from tests.reliability.fuzzing import expect_refusal
from tests.reliability.hypothesis_profile import fuzz_settings

REPO = Path(__file__).resolve().parents[2]
EVAL_CONFIG = REPO / "eval_configs" / "baseline_shortest_val_unseen.yaml"
TRAIN_CONFIG = REPO / "eval_configs" / "train_stage2_r2r.yaml"

NOT_AN_INT = st.one_of(st.text(max_size=4), st.booleans(), st.none(), st.lists(st.integers(), max_size=2),
                       st.floats(allow_nan=True, allow_infinity=True).filter(lambda x: not float(x).is_integer()),
                       st.dictionaries(st.text(max_size=2), st.integers(), max_size=1))
NOT_A_STRING = st.one_of(st.integers(), st.booleans(), st.none(), st.lists(st.text(max_size=2), max_size=2),
                         st.dictionaries(st.text(max_size=2), st.integers(), min_size=1, max_size=1))
NOT_A_NUMBER = st.one_of(st.text(max_size=4).filter(lambda t: not _yaml_number(t)), st.booleans(), st.none(),
                         st.lists(st.floats(), min_size=1, max_size=2))
NOT_A_BOOL = st.one_of(st.integers(), st.text(max_size=4), st.none(), st.lists(st.booleans(), min_size=1, max_size=2))
NOT_A_MAPPING = st.one_of(st.integers(), st.text(max_size=4), st.lists(st.integers(), max_size=2), st.booleans())
NOT_A_PATH = st.one_of(st.integers(), st.booleans(), st.lists(st.text(max_size=2), max_size=2),
                       st.dictionaries(st.text(max_size=2), st.integers(), min_size=1, max_size=1))
BELOW_ONE = st.integers(-1000, 0)

EVAL_FIELDS = {
    "agent": NOT_A_STRING,
    "split": NOT_A_STRING,
    "batch_size": st.one_of(NOT_AN_INT, BELOW_ONE),
    "max_decisions": st.one_of(NOT_AN_INT, BELOW_ONE),
    "max_episodes": st.one_of(NOT_AN_INT.filter(lambda v: v is not None), BELOW_ONE),
    "seed": NOT_AN_INT,
    "output": NOT_A_PATH,
    "data_dir": NOT_A_PATH,
    "progress": NOT_A_BOOL,
    "agent_options": st.one_of(NOT_A_MAPPING, st.none()),
}
"""Each field of ``EvalConfig`` and values it must refuse."""

TRAIN_FIELDS = {
    "max_steps": st.one_of(NOT_AN_INT, BELOW_ONE),
    "seed": NOT_AN_INT,
    "optim.lr": NOT_A_NUMBER,
    "optim.schedule": NOT_A_STRING,
    "batch.effective_batch_size": st.one_of(NOT_AN_INT, BELOW_ONE),
    "batch.per_device_batch_size": st.one_of(NOT_AN_INT, BELOW_ONE),
    "logging.log_every_steps": st.one_of(NOT_AN_INT, BELOW_ONE),
    "data.image_store": NOT_A_MAPPING,
    "data.image_store.cache_size": st.one_of(NOT_AN_INT, st.integers(-50, -1)),
    "checkpoint.keep_last": NOT_AN_INT,
    "model.gradient_checkpointing": NOT_A_BOOL,
}
"""Nested fields of ``TrainConfig`` (dotted) and values it must refuse."""


def _yaml_number(text: str) -> bool:
    try:
        value = yaml.safe_load(text) if text.strip() else ""
    except yaml.YAMLError:
        return False
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _set(config: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    for key in parents:
        config = config[key]
    config[last] = value


def refused(command: str, base: Path, mutate, names) -> None:
    """Write a mutated copy of ``base``; ``tagavlm COMMAND --config copy`` must refuse it cleanly."""
    with tempfile.TemporaryDirectory(prefix="tagavlm-fuzz-") as tmp:
        config = Path(tmp) / base.name
        content = mutate(yaml.safe_load(base.read_text()))
        config.write_bytes(content if isinstance(content, bytes) else yaml.safe_dump(content).encode())
        expect_refusal([command, "--config", config], names=[config.name, *names], protect=[config, REPO / "runs"])


@fuzz_settings(max_examples=20)
@given(field=st.sampled_from(sorted(EVAL_FIELDS)), data=st.data())
def test_eval_yaml_field_of_the_wrong_type_or_range(field, data):
    value = data.draw(EVAL_FIELDS[field], label="value")
    refused("eval", EVAL_CONFIG, lambda cfg: {**cfg, field: value}, [field])


@fuzz_settings()
@given(key=st.text(alphabet="abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=12), value=st.integers())
def test_eval_yaml_unknown_key(key, value):
    assume(key not in {f for f in EvalConfig.__dataclass_fields__})
    refused("eval", EVAL_CONFIG, lambda cfg: {**cfg, key: value}, [f"unknown config key {key}"])


@fuzz_settings()
@given(content=st.one_of(st.binary(min_size=1, max_size=80), st.text(min_size=1, max_size=40).map(str.encode)))
def test_eval_file_that_is_not_a_yaml_mapping_of_known_keys(content):
    try:
        parsed = yaml.safe_load(content.decode("utf-8"))
    except UnicodeDecodeError:
        parsed = "not UTF-8"
    except yaml.YAMLError:
        parsed = "not YAML"
    assume(parsed not in (None, {}))  # an empty file is a valid (all-defaults) config
    assume(not (isinstance(parsed, dict) and set(parsed) <= set(EvalConfig.__dataclass_fields__)))
    refused("eval", EVAL_CONFIG, lambda cfg: content, [])


@fuzz_settings()
@given(field=st.sampled_from(sorted(EVAL_FIELDS)), data=st.data())
def test_set_override_of_the_wrong_type_names_the_field(field, data):
    value = data.draw(EVAL_FIELDS[field], label="value")
    text = yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()
    assume(yaml.safe_load(text) == value or value != value)  # the override parses back to the value (NaN: itself)
    expect_refusal(["eval", "--config", EVAL_CONFIG, "--set", f"{field}={text}"], names=[field],
                   protect=[EVAL_CONFIG, REPO / "runs"])


@fuzz_settings()
@given(text=st.one_of(st.text(alphabet="abc_.", max_size=8),  # no '='
                      st.text(alphabet="abc", max_size=3).map(lambda k: f"{k}..x=1"),
                      st.just("=3"), st.just(" =3"), st.just("batch_size=[1,"), st.just("batch_size={a: ")))
def test_malformed_set_override_is_named(text):
    assume("=" not in text or text.split("=", 1)[0].strip() == "" or ".." in text or text.endswith(("[1,", "{a: ")))
    expect_refusal(["eval", "--config", EVAL_CONFIG, "--set", text], names=["override"],
                   protect=[EVAL_CONFIG, REPO / "runs"])


@fuzz_settings(max_examples=16)
@given(field=st.sampled_from(sorted(TRAIN_FIELDS)), data=st.data())
def test_train_yaml_field_of_the_wrong_type_or_range(field, data):
    value = data.draw(TRAIN_FIELDS[field], label="value")

    def mutate(cfg: dict) -> dict:
        _set(cfg, field, value)
        return cfg

    refused("train", TRAIN_CONFIG, mutate, [field.rsplit(".", 1)[-1]])
