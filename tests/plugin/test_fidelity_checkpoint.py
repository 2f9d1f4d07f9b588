"""Issue 16 §1: a checkpoint in the authors' ``llava_qwen`` layout loads with SigLIP's real input size.

SigLIP so400m-patch14-384 turns a 384 px image into floor((384 - 14) / 14) + 1 = 27 patches a side
(the patch conv has no padding); 27 x 14 = 378 is NOT its input size. The checkpoint is written here
with a 27 x 27 position table and 14 px patches, as the released weights are.
"""
from __future__ import annotations

import json

import pytest
import torch

from tagavlm_plugin.checkpoints import infer_image_size, load_tagavlm
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config
from tagavlm_plugin.processing import TagaVLMProcessor
from tests.plugin.test_checkpoints import (
    SIGLIP_ID,
    TINY_VISION_HEADS,
    llava_qwen_config,
    write_llava_qwen,
)

SO400M_PATCH = 14
SO400M_SIZE = 384
SO400M_GRID = 27
"""Patches a side of so400m-patch14-384, from the conv arithmetic (not from our code)."""


def test_conv_arithmetic_of_the_published_tower():
    assert (SO400M_SIZE - SO400M_PATCH) // SO400M_PATCH + 1 == SO400M_GRID
    assert SO400M_GRID * SO400M_PATCH == 378  # the wrong size the old inference produced


@pytest.mark.parametrize(
    ("name", "patch", "side", "expected"),
    [
        (SIGLIP_ID, 14, 27, 384),  # the released tower
        ("google/siglip-base-patch16-224", 16, 14, 224),
        (SIGLIP_ID, 7, 8, 56),  # the name disagrees with the tensors: the exact-cover size, never 384
        (None, 14, 27, 378),  # no name: the only size the grid covers exactly
    ],
)
def test_infer_image_size(name, patch, side, expected):
    assert infer_image_size(side, patch, name) == expected


def test_authors_layout_loads_at_384_px(tmp_path):
    torch.manual_seed(0)
    writer = TagaVLMForConditionalGeneration(
        tiny_config(vision={"image_size": SO400M_SIZE, "patch_size": SO400M_PATCH})
    ).eval()
    assert writer.vision_tower.embeddings.position_embedding.weight.shape[0] == SO400M_GRID**2
    folder = write_llava_qwen(writer, tmp_path / "release")
    assert json.loads((folder / "config.json").read_text())["mm_vision_tower"] == SIGLIP_ID
    model, tokenizer = load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    assert model.config.vision_config.image_size == SO400M_SIZE
    assert model.config.patch_grid == SO400M_GRID
    processor = TagaVLMProcessor.from_model_config(tokenizer, model.config)
    assert processor.image_processor.image_size == SO400M_SIZE


def test_written_config_is_the_authors_one():
    """The writer's config carries no image size of its own (the loader must infer it)."""
    writer = TagaVLMForConditionalGeneration(tiny_config())
    config = llava_qwen_config(writer, with_star=True)
    assert not any("image_size" in key for key in config)
