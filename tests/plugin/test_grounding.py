"""The REVERIE grounding prompt: structure, answers, crops of 640 x 480 boxes from any view size."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from tagavlm_plugin.constants import IMAGE_PLACEHOLDER
from tagavlm_plugin.grounding import (
    GroundingConfig,
    ObjectCrop,
    build_grounding_prompt,
    crop_object,
    object_image,
    parse_object_answer,
)
from tagavlm_plugin.prompt import ANSWER_END, IM_START, chatml

OBJECTS = [ObjectCrop("67", "vpA", 14, (386, 29, 254, 451)), ObjectCrop("5", "vpA", 3, (0, 0, 64, 48)),
           ObjectCrop("12", "vpA", 20, (100, 100, 10, 10))]


def test_prompt_layout_and_answers():
    prompt = build_grounding_prompt("Go to the  bathroom\nand clean the mirror", OBJECTS)
    assert prompt.user == ("<nav>Go to the bathroom and clean the mirror</nav>candidate objects:{"
                           "<obj><idx>1</idx><image></obj><obj><idx>2</idx><image></obj>"
                           "<obj><idx>3</idx><image></obj>}")
    assert prompt.text == chatml(prompt.system, prompt.user) and prompt.text.count(IMAGE_PLACEHOLDER) == 3
    assert prompt.valid_actions == {"<obj>1</obj>": "67", "<obj>2</obj>": "5", "<obj>3</obj>": "12"}
    assert prompt.answer_text("5") == "<obj>2</obj>" + ANSWER_END
    assert [prompt.target_of(parse_object_answer(a)) for a in prompt.valid_actions] == ["67", "5", "12"]
    with pytest.raises(ValueError, match="not a candidate"):
        prompt.answer_text("99")
    with pytest.raises(ValueError, match="names no candidate"):
        prompt.target_of(4)


def test_parse_object_answer_never_raises():
    assert parse_object_answer("<obj> 3 </obj>") == 3
    assert parse_object_answer("<OBJ>2" + ANSWER_END) == 2
    assert parse_object_answer("the second one") is None
    assert parse_object_answer(None) is None


@pytest.mark.parametrize("bad, match", [
    ([], "no candidate objects"),
    ([OBJECTS[0], OBJECTS[0]], "object ids repeat"),
])
def test_bad_candidate_lists_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        build_grounding_prompt("find it", bad)


def test_reserved_strings_are_refused():
    with pytest.raises(ValueError, match="build_grounding_prompt: instruction contains"):
        build_grounding_prompt(f"find {IMAGE_PLACEHOLDER}", OBJECTS)
    with pytest.raises(ValueError, match="GroundingConfig.system_prompt"):
        GroundingConfig(system_prompt=f"{IM_START}system")
    custom = build_grounding_prompt("find it", OBJECTS, GroundingConfig(system_prompt="Pick one."))
    assert custom.system == "Pick one."


def _view(width: int, height: int) -> Image.Image:
    """A view with a red block over the 640 x 480 box (320, 240, 160, 120), scaled to the view size."""
    pixels = np.zeros((height, width, 3), np.uint8)
    pixels[height // 2:height * 3 // 4, width // 2:width * 3 // 4] = (255, 0, 0)
    return Image.fromarray(pixels)


@pytest.mark.parametrize("size", [(640, 480), (64, 48), (320, 240)])
def test_crops_scale_the_box_to_the_store_size(size):
    crop = np.asarray(crop_object(_view(*size), (320, 240, 160, 120)))
    assert crop.shape == (size[1] // 4, size[0] // 4, 3)
    assert (crop == (255, 0, 0)).all()


def test_crops_stay_inside_the_image_and_are_never_empty():
    view = _view(64, 48)
    assert crop_object(view, (639, 479, 1, 1)).size == (1, 1)
    assert crop_object(view, (630, 470, 40, 40)).size == (1, 1)  # clipped at the border
    assert crop_object(view, (0, 0, 640, 480)).size == (64, 48)


def test_object_image_reads_the_named_view():
    class Store:
        def view(self, scan, viewpoint, view_index):
            assert (scan, viewpoint, view_index) == ("scanX", "vpA", 14)
            return _view(64, 48)

    image = object_image(Store(), "scanX", ObjectCrop("67", "vpA", 14, (320, 240, 160, 120)))
    assert image.size == (16, 12)
