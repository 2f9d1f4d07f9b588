"""Leaderboard submission writer and validator: every malformed case names the first bad entry."""
from __future__ import annotations

import copy
import json

import pytest

from harness_adapters.builtin.baselines import ShortestAgent
from harness_adapters.builtin.env import R2RBatchEnv
from harness_adapters.builtin.runner import run_episodes
from harness_adapters.builtin.submission import (
    SubmissionError,
    build_submission,
    validate_submission,
    validate_submission_file,
    write_submission,
)
from tests.adapters.builtin_world import write_world


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    world = write_world(tmp_path_factory.mktemp("world"), n_paths=4)
    env = R2RBatchEnv(world, "val_tiny", batch_size=4)
    results = run_episodes(env, ShortestAgent(env.shortest_paths), env.data)
    return env, build_submission(results)


def test_valid_submission_round_trip(setup, tmp_path):
    env, sub = setup
    validate_submission(sub, env.data, env.connectivity)
    path = write_submission(tmp_path / "submit_val_tiny.json", sub, env.data, env.connectivity)
    loaded = json.loads(path.read_text())
    assert loaded == sub and loaded[0]["trajectory"][0][0] == env.data[0]["path"][0]
    assert all(len(t) == 3 for e in loaded for t in e["trajectory"])
    validate_submission_file(path, env.data, env.connectivity)


def _broken(sub, fn):
    bad = copy.deepcopy(sub)
    fn(bad)
    return bad


CASES = [
    (lambda s: s.__setitem__(1, "oops"), r"entry 1: expected an object"),
    (lambda s: s[2].pop("trajectory"), r"entry 2: missing 'trajectory'"),
    (lambda s: s[0].__setitem__("instr_id", 17), r"entry 0: instr_id must be a string"),
    (lambda s: s[3].__setitem__("instr_id", "999_0"), r"entry 3 \(instr_id 999_0\): unknown instr_id"),
    (lambda s: s[4].__setitem__("instr_id", s[1]["instr_id"]), r"entry 4 \(instr_id 0_1\): duplicate instr_id"),
    (lambda s: s[5].__setitem__("trajectory", []), r"entry 5 \(instr_id 1_2\): trajectory must be a non-empty list"),
    (lambda s: s[0]["trajectory"].__setitem__(1, ["x", 0.0]),
     r"entry 0 \(instr_id 0_0\), trajectory\[1\]: expected \[viewpoint"),
    (lambda s: s[0]["trajectory"][1].__setitem__(0, "ghost"),
     r"trajectory\[1\]: 'ghost' is not an included viewpoint of scan grid"),
    (lambda s: s[0]["trajectory"][1].__setitem__(1, float("nan")),
     r"trajectory\[1\]: heading and elevation must be finite"),
    (lambda s: s[0]["trajectory"][1].__setitem__(2, True), r"trajectory\[1\]: heading and elevation must be finite"),
    (lambda s: s[0]["trajectory"].pop(0), r"entry 0 \(instr_id 0_0\), trajectory\[0\]: trajectory must start at"),
    (lambda s: s[0]["trajectory"].pop(1), r"trajectory\[1\]: move .* is not an edge"),
    (lambda s: s.pop(), r"instr_id 3_2 is missing \(1 of 12 episodes missing\)"),
]


@pytest.mark.parametrize("breaker, message", CASES)
def test_validator_names_first_bad_entry(setup, breaker, message):
    env, sub = setup
    with pytest.raises(SubmissionError, match=message):
        validate_submission(_broken(sub, breaker), env.data, env.connectivity)


def test_validator_top_level_and_partial(setup, tmp_path):
    env, sub = setup
    with pytest.raises(SubmissionError, match="must be a JSON list"):
        validate_submission({"a": 1}, env.data, env.connectivity)
    validate_submission(sub[:3], env.data, env.connectivity, require_all=False)
    bad_file = tmp_path / "bad.json"
    bad_file.write_text("[{")
    with pytest.raises(SubmissionError, match="bad.json: not valid JSON"):
        validate_submission_file(bad_file, env.data, env.connectivity)
    with pytest.raises(SubmissionError, match="not found"):
        validate_submission_file(tmp_path / "none.json", env.data, env.connectivity)


def test_turning_in_place_is_allowed(setup):
    env, sub = setup
    turned = _broken(sub, lambda s: s[0]["trajectory"].insert(1, [s[0]["trajectory"][0][0], 1.0, 0.5]))
    validate_submission(turned, env.data, env.connectivity)
