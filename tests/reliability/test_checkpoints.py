"""Fuzzed checkpoint folders through ``tagavlm convert``: every bad file is a clean refusal.

``convert`` reads everything a checkpoint holds (``config.json``, the safetensors shards, the shard
index, the tokenizer files) before writing anything, so it is the CLI entry that sees every file.
Each generated folder must give exit 2, a ``tagavlm convert: error:`` line naming the file (or, for a
header that still parses but no longer matches the model, the checkpoint folder), no traceback, an
unchanged source folder and no destination.
"""
from __future__ import annotations

import json
import shutil
import struct
import tempfile
from pathlib import Path

import pytest
import torch
from hypothesis import given
from hypothesis import strategies as st

from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer
from tests.reliability.fuzzing import expect_refusal
from tests.reliability.hypothesis_profile import fuzz_settings

REPO = Path(__file__).resolve().parents[2]
SAFETENSORS_LENGTH_BYTES = 8
"""A safetensors file starts with the header length as a little-endian u64."""
NOT_WHITESPACE = st.sampled_from(b"x{}[]:,\"0129-AZ\xff\x00")
"""Replacement bytes that cannot leave a JSON header meaning the same thing."""

INT_FIELDS = ("text_config.hidden_size", "text_config.num_hidden_layers", "text_config.num_attention_heads",
              "text_config.intermediate_size", "vision_config.hidden_size", "vision_config.patch_size",
              "vision_config.image_size", "pool_stride")
NOT_AN_INT = st.one_of(st.text(max_size=4), st.lists(st.integers(), max_size=2), st.integers(-64, -1),
                       st.floats(allow_nan=True, allow_infinity=True).filter(lambda x: not float(x).is_integer()),
                       st.dictionaries(st.text(max_size=2), st.integers(), max_size=1))
CHOICE_FIELDS = ("projector_type", "pool_mode", "star_init")
NOT_A_CHOICE = st.one_of(st.text(max_size=6).filter(lambda t: t not in {"mlp2x_gelu", "linear", "bilinear", "average",
                                                                         "max", "zero", "normal"}),
                         st.integers(), st.lists(st.text(max_size=2), max_size=2))


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("fuzz_ckpt") / "ckpt"
    TagaVLMForConditionalGeneration(tiny_config()).save_pretrained(folder)
    tiny_tokenizer().save_pretrained(folder)
    return folder


def refused(source_of, mutate, names_of) -> None:
    """Copy the checkpoint, ``mutate(copy)``, and expect ``convert copy dst`` to refuse cleanly."""
    with tempfile.TemporaryDirectory(prefix="tagavlm-fuzz-") as tmp:
        src = Path(tmp) / "src"
        shutil.copytree(source_of, src)
        mutate(src)
        dst = Path(tmp) / "dst"
        expect_refusal(["convert", str(src), str(dst), "--no-progress"], names=names_of(src), protect=[src])
        assert not dst.exists(), "a refused convert created its destination"


def _set(config: dict, dotted: str, value) -> None:
    *parents, last = dotted.split(".")
    for key in parents:
        config = config[key]
    config[last] = value


@fuzz_settings()
@given(field=st.sampled_from(INT_FIELDS + CHOICE_FIELDS), data=st.data())
def test_config_json_field_of_the_wrong_type_or_value(checkpoint, field, data):
    value = data.draw(NOT_AN_INT if field in INT_FIELDS else NOT_A_CHOICE, label="value")

    def mutate(src: Path) -> None:
        config = json.loads((src / "config.json").read_text())
        _set(config, field, value)
        (src / "config.json").write_text(json.dumps(config))

    refused(checkpoint, mutate, lambda src: [str(src / "config.json")])


@fuzz_settings()
@given(content=st.one_of(st.binary(max_size=40), st.text(max_size=20).map(str.encode),
                         st.sampled_from([b"[]", b"null", b"3", b'"x"', b"{}"])))
def test_config_json_that_is_not_a_json_object(checkpoint, content):
    refused(checkpoint, lambda src: (src / "config.json").write_bytes(content), lambda src: [str(src / "config.json")])


@fuzz_settings()
@given(fraction=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_safetensors(checkpoint, fraction):
    def mutate(src: Path) -> None:
        weights = src / "model.safetensors"
        data = weights.read_bytes()
        weights.write_bytes(data[: int(fraction * len(data))])

    refused(checkpoint, mutate, lambda src: [str(src / "model.safetensors")])


@fuzz_settings()
@given(position=st.floats(0.0, 1.0, exclude_max=True), replacement=NOT_WHITESPACE)
def test_corrupted_safetensors_header(checkpoint, position, replacement):
    """One header byte outside ``__metadata__`` replaced: the file no longer describes the tensors."""
    def mutate(src: Path) -> None:
        weights = src / "model.safetensors"
        data = bytearray(weights.read_bytes())
        (length,) = struct.unpack("<Q", data[:SAFETENSORS_LENGTH_BYTES])
        header = data[SAFETENSORS_LENGTH_BYTES: SAFETENSORS_LENGTH_BYTES + length]
        meta_start = header.find(b'"__metadata__"')
        meta_end = header.find(b"}", meta_start) + 1
        editable = [i for i in range(len(header.rstrip(b" "))) if not meta_start <= i < meta_end]
        index = editable[int(position * len(editable))]
        if header[index] == replacement:
            replacement_byte = ord("x") if replacement != ord("x") else ord("y")
        else:
            replacement_byte = replacement
        data[SAFETENSORS_LENGTH_BYTES + index] = replacement_byte
        weights.write_bytes(bytes(data))

    refused(checkpoint, mutate, lambda src: [str(src)])


@fuzz_settings()
@given(content=st.one_of(st.binary(max_size=60), st.text(max_size=30).map(str.encode),
                         st.recursive(st.none() | st.booleans() | st.integers() | st.text(max_size=4),
                                      lambda inner: st.lists(inner, max_size=3)
                                      | st.dictionaries(st.text(max_size=4), inner, max_size=3),
                                      max_leaves=6).map(lambda v: json.dumps(v).encode())))
def test_bad_shard_index(checkpoint, content):
    refused(checkpoint, lambda src: (src / "model.safetensors.index.json").write_bytes(content),
            lambda src: [str(src / "model.safetensors.index.json")])


@fuzz_settings()
@given(content=st.one_of(st.binary(min_size=1, max_size=60).filter(lambda b: not _is_json(b)),
                         st.text(min_size=1, max_size=30).map(str.encode).filter(lambda b: not _is_json(b))))
def test_tokenizer_json_that_is_not_json(checkpoint, content):
    refused(checkpoint, lambda src: (src / "tokenizer.json").write_bytes(content),
            lambda src: [str(src / "tokenizer.json")])


@fuzz_settings()
@given(value=st.one_of(st.lists(st.integers(), max_size=3), st.integers(), st.text(max_size=5), st.none(),
                       st.dictionaries(st.sampled_from(["version", "model", "added_tokens", "x"]), st.integers(),
                                       max_size=3)))
def test_tokenizer_json_that_is_json_but_not_a_tokenizer(checkpoint, value):
    refused(checkpoint, lambda src: (src / "tokenizer.json").write_text(json.dumps(value)), lambda src: [str(src)])


def _is_json(content: bytes) -> bool:
    try:
        json.loads(content)
    except (ValueError, UnicodeDecodeError):
        return False
    return True


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_shipped_gpu_eval_config_on_a_cpu_machine_names_the_device(checkpoint, tmp_path, data_dir):
    """The 0.5B config sets ``device: cuda``: on a CPU-only torch the refusal says what to change."""
    h5py = pytest.importorskip("h5py")
    views = tmp_path / "views.h5"
    h5py.File(views, "w").close()
    (tmp_path / "skybox").mkdir()
    config = REPO / "eval_configs" / "r2r_val_unseen_tagavlm_0.5b.yaml"
    expect_refusal(["eval", "--config", config, "--data-dir", data_dir, "--no-progress",
                    "--set", f"agent_options.checkpoint={checkpoint}",
                    "--set", f"agent_options.image_store.path={views}",
                    "--set", f"agent_options.image_store.skybox_root={tmp_path / 'skybox'}",
                    "--set", f"output={tmp_path / 'run'}"],
                   names=["device: 'cuda' is not available", "available: cpu", "--set agent_options.device=cpu"],
                   protect=[checkpoint, config])
