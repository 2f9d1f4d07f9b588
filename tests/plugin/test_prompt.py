"""The Interleaved Navigation Prompt: golden texts, node/image contract, action spaces, parsing.

Golden files live in ``tests/golden/``. After an intended prompt change, regenerate them with

    TAGAVLM_UPDATE_GOLDEN=1 .venv/bin/python -m pytest -q tests/plugin/test_prompt.py

and review the diff: a changed prompt invalidates trained checkpoints' expectations.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from tagavlm_plugin.config_utils import ConfigError, from_dict
from tagavlm_plugin.prompt import (
    ANSWER_END,
    IM_START,
    IMAGE_PLACEHOLDER,
    STOP_ANSWER,
    NavPrompt,
    PromptConfig,
    build_prompt,
    chatml,
    parse_answer,
    valid_answer_index,
)
from tagavlm_plugin.topo_map import TopoMap
from tests.golden.recorded_episode import INSTRUCTION, WALK, recorded_maps

GOLDEN_DIR = Path(__file__).resolve().parents[1] / "golden"
UPDATE_GOLDEN = os.environ.get("TAGAVLM_UPDATE_GOLDEN") == "1"
BACKTRACK_STEP = 3  # WALK[3] is the return to vpA along vpC -> vpB -> vpA

VARIANTS = {
    "images_first": PromptConfig(layout="images_first"),
    "local": PromptConfig(action_space="local"),
    "text_map": PromptConfig(text_map=True),
}


def _check_golden(name: str, actual: str) -> None:
    path = GOLDEN_DIR / name
    if UPDATE_GOLDEN:
        path.write_text(actual, encoding="utf-8")
    assert path.is_file(), f"missing golden file {path}; run with TAGAVLM_UPDATE_GOLDEN=1 to create it"
    expected = path.read_text(encoding="utf-8")
    assert actual == expected, f"prompt differs from {path} (TAGAVLM_UPDATE_GOLDEN=1 regenerates it)"


def _describe(prompt: NavPrompt) -> dict:
    return {
        "nodes": [
            {
                "index": n.index,
                "viewpoint": n.viewpoint,
                "kind": n.kind,
                "image": n.image.kind,
                "views": [list(v) for v in n.image.views],
            }
            for n in prompt.nodes
        ],
        "valid_actions": prompt.valid_actions,
        "node_distances": prompt.node_distances.round(6).tolist(),
    }


@pytest.fixture(scope="module")
def maps() -> list[TopoMap]:
    return recorded_maps()


# ---------------------------------------------------------------------------- golden files
def test_recorded_episode_matches_golden_prompts(maps: list[TopoMap]) -> None:
    described = []
    for step, topo in enumerate(maps):
        prompt = build_prompt(INSTRUCTION, topo)
        _check_golden(f"inp_step{step}.txt", prompt.text)
        described.append(_describe(prompt))
    _check_golden("inp_episode_nodes.json", json.dumps(described, indent=1) + "\n")


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_ablation_variants_match_golden_prompts(maps: list[TopoMap], variant: str) -> None:
    prompt = build_prompt(INSTRUCTION, maps[BACKTRACK_STEP], VARIANTS[variant])
    _check_golden(f"inp_step{BACKTRACK_STEP}_{variant}.txt", prompt.text)


# ---------------------------------------------------------------------------- structure
@pytest.mark.parametrize("config", [PromptConfig(), *VARIANTS.values()], ids=["default", *VARIANTS])
def test_one_image_per_node_in_node_order(maps: list[TopoMap], config: PromptConfig) -> None:
    for topo in maps:
        prompt = build_prompt(INSTRUCTION, topo, config)
        assert prompt.text.count(IMAGE_PLACEHOLDER) == len(prompt.nodes) == len(topo)
        assert [n.index for n in prompt.nodes] == list(range(1, len(prompt.nodes) + 1))
        assert prompt.viewpoints == topo.node_order()
        assert IMAGE_PLACEHOLDER not in prompt.system
        if config.layout == "interleaved":
            # The i-th placeholder sits inside the tag of node i.
            tagged = re.findall(r"<idx>(\d+)</idx>" + re.escape(IMAGE_PLACEHOLDER), prompt.user)
            assert [int(i) for i in tagged] == [n.index for n in prompt.nodes]
        else:
            assert prompt.user.startswith(IMAGE_PLACEHOLDER * len(prompt.nodes) + "\n<nav>")
            assert re.findall(r"<idx>(\d+)</idx></node>", prompt.user) == [str(n.index) for n in prompt.nodes]


def test_chatml_framing_single_system_header(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[-1])
    assert prompt.text == chatml(prompt.system, prompt.user)
    assert prompt.text.startswith(f"{IM_START}system\n")
    assert prompt.text.endswith(f"{IM_START}assistant\n")
    assert prompt.text.count(f"{IM_START}system") == 1 and prompt.text.count(IM_START) == 3
    # Training and inference: building twice (and from a snapshot) is byte-identical.
    assert build_prompt(INSTRUCTION, maps[-1].copy()).text == prompt.text


def test_sections_and_kinds_after_backtrack(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[BACKTRACK_STEP])
    kinds = [(n.index, n.viewpoint, n.kind) for n in prompt.nodes]
    assert kinds == [
        (1, "vpB", "visited"), (2, "vpC", "visited"), (3, "vpA", "current"),
        (4, "vpD", "candidate"), (5, "vpE", "candidate"), (6, "vpF", "candidate"),
    ]
    assert "historical observation:{<node><idx>1</idx><image></node><node><idx>2</idx><image></node>};" in prompt.user
    assert ";current observation:{<node><idx>3</idx><image></node>};" in prompt.user
    assert build_prompt(INSTRUCTION, maps[0]).user.count("historical observation:{};") == 1
    # Instruction whitespace is normalised to one line.
    assert (
        "<nav>Walk past the sofa to the end of the hall, then turn back and wait by the front door.</nav>"
        in prompt.user
    )


def test_node_images(maps: list[TopoMap]) -> None:
    final = build_prompt(INSTRUCTION, maps[-1])
    by_vp = {n.viewpoint: n for n in final.nodes}
    assert all(by_vp[vp].image.kind == "panorama" and by_vp[vp].image.views == () for vp in set(WALK))
    # vpE was seen from vpB (visited 2nd) and from vpD (visited 4th): side by side in that order.
    assert by_vp["vpE"].image.kind == "views"
    assert by_vp["vpE"].image.views == (("vpB", 12), ("vpD", 15))


def test_distance_matrix_in_node_order(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[-1])
    np.testing.assert_array_equal(prompt.distance_matrix(), maps[-1].distance_matrix(prompt.viewpoints))
    d = prompt.distance_matrix()
    # vpE -> vpB -> vpC -> vpF: both ends are candidates, the intermediates visited.
    assert d[prompt.index_of("vpE") - 1, prompt.index_of("vpF") - 1] == pytest.approx(9.0)
    d[0, 0] = 99.0  # a copy: the prompt is unchanged
    assert prompt.node_distances[0, 0] == 0.0


# ---------------------------------------------------------------------------- actions and answers
def test_global_action_space_is_stop_plus_every_node_but_current(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[BACKTRACK_STEP])
    assert prompt.node_ids_in_action_space == [0, 1, 2, 4, 5, 6]
    assert prompt.valid_actions == {
        "<stop>": None, "<node>1</node>": "vpB", "<node>2</node>": "vpC",
        "<node>4</node>": "vpD", "<node>5</node>": "vpE", "<node>6</node>": "vpF",
    }
    with pytest.raises(ValueError, match="'vpA' \\(node 3\\) is not in the global action space"):
        prompt.answer_text("vpA")


def test_local_action_space_is_stop_plus_current_neighbours(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[BACKTRACK_STEP], PromptConfig(action_space="local"))
    assert prompt.valid_targets == {0: None, 1: "vpB", 4: "vpD"}
    with pytest.raises(ValueError, match="local action space"):
        prompt.answer_text("vpF")
    assert "directly connected to the current node" in prompt.system


def test_answers_round_trip_through_the_parser(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[-1])
    for answer, target in prompt.valid_actions.items():
        text = prompt.answer_text(target)
        assert text == answer + ANSWER_END and prompt.answer_text(target, with_end=False) == answer
        assert prompt.target_of(parse_answer(text)) == target
    assert prompt.answer_text(None) == STOP_ANSWER + ANSWER_END
    with pytest.raises(KeyError, match="'vpZ'"):
        prompt.answer_text("vpZ")
    with pytest.raises(ValueError, match="answer index 99"):
        prompt.target_of(99)


@pytest.mark.parametrize(
    "text, expected",
    [
        ("<node>3</node>", 3),
        ("  <node> 12 </node>\n", 12),
        ("<NODE>4</Node><|im_end|>", 4),
        ("I think <node>2</node> or <node>5</node>", 2),
        ("<stop>", 0),
        ("< stop >", 0),
        ("<stop><node>3</node>", 0),
        ("<node>0</node>", 0),
        ("<node>7", 7),  # truncated generation
        ("<node>7<|im_end|>", 7),
        ("<node>7 and more", None),
        ("<node>x</node>", None),
        ("node 3", None),
        ("", None),
        (None, None),
        (3, None),
        (b"<node>1</node>", None),
    ],
)
def test_parse_answer_never_raises(text: object, expected: int | None) -> None:
    assert parse_answer(text) == expected


def test_valid_answer_index_filters_by_action_space() -> None:
    valid = {0: None, 2: "b"}
    assert valid_answer_index("<node>2</node>", valid) == 2
    assert valid_answer_index("<node>3</node>", valid) is None
    assert valid_answer_index("garbage", valid) is None


# ---------------------------------------------------------------------------- config and errors
def test_prompt_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="PromptConfig.layout: 'sideways'"):
        PromptConfig(layout="sideways")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PromptConfig.action_space"):
        PromptConfig(action_space="everywhere")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PromptConfig.text_map"):
        PromptConfig(text_map="yes")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PromptConfig.system_prompt: must not contain '<image>'"):
        PromptConfig(system_prompt="look at <image>")
    with pytest.raises(ConfigError, match="layout"):
        from_dict(PromptConfig, {"layout": "sideways"}, "tagavlm.prompt")
    parsed = from_dict(PromptConfig, {"layout": "images_first", "text_map": True})
    assert parsed == PromptConfig("images_first", text_map=True)


def test_system_prompt_override_and_bad_inputs(maps: list[TopoMap]) -> None:
    prompt = build_prompt(INSTRUCTION, maps[0], PromptConfig(system_prompt="Navigate."))
    assert prompt.text.startswith(f"{IM_START}system\nNavigate.<|im_end|>\n")
    with pytest.raises(ValueError, match="reserved string '<image>'"):
        build_prompt("go to the <image>", maps[0])
    with pytest.raises(ValueError, match="reserved string '<\\|im_end\\|>'"):
        build_prompt("go<|im_end|>", maps[0])
    with pytest.raises(ValueError, match="map is empty"):
        build_prompt("go", TopoMap())
