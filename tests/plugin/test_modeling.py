"""TagaVLM assembly: equivalence with stock transformers models, STAR effect, errors, save/load, generate."""
from __future__ import annotations

import pytest
import torch
from transformers import (
    AutoConfig,
    AutoModelForImageTextToText,
    LlavaOnevisionConfig,
    LlavaOnevisionForConditionalGeneration,
    Qwen2ForCausalLM,
    SiglipVisionConfig,
)

from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration, position_ids_from_mask
from tagavlm_plugin.presets import TINY_IMAGE_TOKEN_ID, tiny_config

EXACT = 1e-6
PAD_ID = 0
IMG = TINY_IMAGE_TOKEN_ID


def build(seed: int = 0, **overrides) -> TagaVLMForConditionalGeneration:
    torch.manual_seed(seed)
    return TagaVLMForConditionalGeneration(tiny_config(**overrides)).eval()


def set_star_weights(model: TagaVLMForConditionalGeneration, std: float, seed: int = 1) -> None:
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for layer in model.language_model.layers:
            projection = layer.self_attn.star_proj
            projection.weight.copy_(torch.randn(projection.weight.shape, generator=generator) * std)
            projection.bias.copy_(torch.randn(projection.bias.shape, generator=generator) * std)


def batch_of_three(image_size: int) -> dict[str, torch.Tensor]:
    """Three rows, left padding, 2 / 1 / 3 images; distances zero-padded to K = 3."""
    input_ids = torch.tensor(
        [
            [PAD_ID, PAD_ID, 5, 6, IMG, 7, IMG, 8],
            [PAD_ID, PAD_ID, PAD_ID, PAD_ID, 9, IMG, 10, 11],
            [12, IMG, 13, IMG, 14, IMG, 15, 16],
        ]
    )
    attention_mask = (input_ids != PAD_ID).long()
    generator = torch.Generator().manual_seed(3)
    pixel_values = torch.randn(6, 3, image_size, image_size, generator=generator)
    node_distances = torch.zeros(3, 3, 3)
    node_distances[0, :2, :2] = torch.tensor([[0.0, 4.0], [4.0, 0.0]])
    node_distances[2] = torch.tensor([[0.0, 2.5, 7.0], [2.5, 0.0, 4.5], [7.0, 4.5, 0.0]])
    return {
        "input_ids": input_ids,
        "attention_mask": attention_mask,
        "pixel_values": pixel_values,
        "node_distances": node_distances,
    }


def expand_for_stock(input_ids, attention_mask, tokens_per_image, token_id):
    """Stock LLaVA models expect one placeholder per visual token: expand and left-pad as we do."""
    rows, masks = [], []
    for ids, mask in zip(input_ids.tolist(), attention_mask.tolist()):
        row, row_mask = [], []
        for token, keep in zip(ids, mask):
            count = tokens_per_image if token == IMG else 1
            row += [token_id if token == IMG else token] * count
            row_mask += [keep] * count
        rows.append(row)
        masks.append(row_mask)
    width = max(len(row) for row in rows)
    ids = torch.tensor([[PAD_ID] * (width - len(r)) + r for r in rows])
    mask = torch.tensor([[0] * (width - len(m)) + m for m in masks])
    return ids, mask


def test_tiny_config_shapes_and_validation():
    config = tiny_config()
    assert config.patch_grid == 8 and config.pooled_grid == 3 and config.tokens_per_image == 10
    assert config.num_vision_layers_kept == config.vision_config.num_hidden_layers - 1
    assert tiny_config(pool_stride=2).tokens_per_image == 17
    assert tiny_config(pool_mode="average", pool_stride=3).tokens_per_image == 2 * 2 + 1
    assert tiny_config(use_image_newline=False).tokens_per_image == 9
    with pytest.raises(ValueError, match="pool_stride"):
        tiny_config(pool_stride=0)
    with pytest.raises(ValueError, match="star_init"):
        tiny_config(star_init="uniform")
    with pytest.raises(ValueError, match="image_token_id"):
        tiny_config(image_token_id=10_000)
    with pytest.raises(ValueError, match="vision_feature_layer"):
        tiny_config(vision_feature_layer=-5)


def test_default_config_is_the_released_82_token_layout():
    vision = SiglipVisionConfig(image_size=384, patch_size=14, num_hidden_layers=27)
    config = tiny_config(vision={"image_size": 384, "patch_size": 14}, vision_feature_layer=-2)
    assert config.patch_grid == 27 and config.tokens_per_image == 82
    assert vision.num_hidden_layers + 1 - 2 == 26  # the model keeps 26 of 27 SigLIP layers


def test_text_only_equals_stock_qwen2_with_left_padding():
    model = build(star_init="normal", star_std=0.5)  # STAR has no effect without images
    stock = Qwen2ForCausalLM(model.config.text_config).eval()
    weights = {k[len("model.language_model."):]: v for k, v in model.state_dict().items() if "language_model" in k}
    missing, unexpected = stock.model.load_state_dict(weights, strict=False)
    assert not missing and all("star_proj" in key for key in unexpected)
    stock.lm_head.load_state_dict(model.lm_head.state_dict())
    input_ids = torch.tensor([[PAD_ID, PAD_ID, 5, 6, 7], [PAD_ID, 8, 9, 10, 11], [12, 13, 14, 15, 16]])
    attention_mask = (input_ids != PAD_ID).long()
    with torch.no_grad():
        ours = model(input_ids=input_ids, attention_mask=attention_mask).logits
        theirs = stock(
            input_ids=input_ids,
            attention_mask=attention_mask,
            position_ids=position_ids_from_mask(attention_mask, input_ids.shape[1]),
        ).logits
    valid = attention_mask.bool()
    assert (ours[valid] - theirs[valid]).abs().max() <= EXACT


def stock_onevision_for(model: TagaVLMForConditionalGeneration, video_token_id: int):
    """A stock LLaVA-OneVision whose video path computes exactly our visual tokens (pool stride 2)."""
    config = model.config
    stock_config = LlavaOnevisionConfig(
        vision_config=config.vision_config.to_dict(),
        text_config=config.text_config.to_dict(),
        vision_feature_layer=config.vision_feature_layer,
        vision_feature_select_strategy="full",
        image_token_index=video_token_id - 1,
        video_token_index=video_token_id,
        tie_word_embeddings=False,
    )
    stock = LlavaOnevisionForConditionalGeneration(stock_config).eval()
    missing, unexpected = stock.load_state_dict(model.state_dict(), strict=False)
    last = config.vision_config.num_hidden_layers - 1
    # The stock tower also holds the layer we drop and a post-layernorm; neither feeds the video path.
    assert all(f"encoder.layers.{last}." in key or "post_layernorm" in key for key in missing), missing
    assert all("star_proj" in key for key in unexpected), unexpected
    return stock


def test_images_zero_star_equal_stock_llava_onevision_batch3_padding():
    model = build(pool_stride=2)
    assert model.config.tokens_per_image == 17
    video_token_id = IMG - 1
    stock = stock_onevision_for(model, video_token_id)
    batch = batch_of_three(model.config.vision_config.image_size)
    stock_ids, stock_mask = expand_for_stock(
        batch["input_ids"], batch["attention_mask"], model.config.tokens_per_image, video_token_id
    )
    with torch.no_grad():
        ours = model(**batch)
        theirs = stock(
            input_ids=stock_ids,
            attention_mask=stock_mask,
            position_ids=position_ids_from_mask(stock_mask, stock_ids.shape[1]),
            pixel_values_videos=batch["pixel_values"][:, None],  # (N, 1 frame, 3, S, S)
        ).logits
        stock_tokens = stock.model.get_video_features(
            batch["pixel_values"][:, None], vision_feature_layer=-2, vision_feature_select_strategy="full"
        ).pooler_output
    assert torch.equal(ours.attention_mask, stock_mask)
    assert (model.encode_images(batch["pixel_values"]) - stock_tokens).abs().max() <= EXACT
    valid = stock_mask.bool()
    assert (ours.logits[valid] - theirs[valid]).abs().max() <= EXACT


def test_precomputed_image_features_equal_pixel_values():
    model = build()
    batch = batch_of_three(model.config.vision_config.image_size)
    pixel_values = batch.pop("pixel_values")
    with torch.no_grad():
        from_pixels = model(**batch, pixel_values=pixel_values).logits
        from_features = model(**batch, image_features=model.encode_images(pixel_values)).logits
    assert torch.equal(from_pixels, from_features)


def test_node_index_and_expanded_labels():
    model = build()
    tokens = model.config.tokens_per_image
    input_ids = torch.tensor([[5, IMG, 6, IMG, 7]])
    labels = torch.tensor([[-100, -100, -100, -100, 7]])
    with torch.no_grad():
        out = model(
            input_ids=input_ids,
            pixel_values=torch.randn(2, 3, 56, 56),
            node_distances=torch.tensor([[[0.0, 1.0], [1.0, 0.0]]]),
            labels=labels,
        )
    expected_nodes = [-1] + [0] * tokens + [-1] + [1] * tokens + [-1]
    assert out.node_index[0].tolist() == expected_nodes
    assert out.labels[0].tolist() == [-100] * (len(expected_nodes) - 1) + [7]
    assert out.loss is not None and torch.isfinite(out.loss)


def star_logits(model, input_ids, num_images, distances):
    generator = torch.Generator().manual_seed(7)
    pixel_values = torch.randn(num_images, 3, 56, 56, generator=generator)
    with torch.no_grad():
        return model(input_ids=input_ids, pixel_values=pixel_values, node_distances=distances).logits


def test_nonzero_star_changes_logits_only_with_two_distant_nodes():
    base = build()
    star = build()
    set_star_weights(star, std=1.0)
    one_image = torch.tensor([[5, IMG, 6, 7]])
    two_images = torch.tensor([[5, IMG, 6, IMG, 7]])
    zero = torch.zeros(1, 1, 1)
    assert torch.equal(star_logits(base, one_image, 1, zero), star_logits(star, one_image, 1, zero))
    same_place = torch.zeros(1, 2, 2)
    diff = star_logits(base, two_images, 2, same_place) - star_logits(star, two_images, 2, same_place)
    assert diff.abs().max() <= EXACT
    apart = torch.tensor([[[0.0, 6.0], [6.0, 0.0]]])
    assert (star_logits(base, two_images, 2, apart) - star_logits(star, two_images, 2, apart)).abs().max() > 1e-3


def test_without_image_newline_and_with_average_pooling():
    model = build(use_image_newline=False, pool_mode="average")
    assert model.model.image_newline is None
    features = model.encode_images(torch.randn(2, 3, 56, 56))
    assert features.shape == (2, 2 * 2, 64) == (2, model.config.tokens_per_image, 64)


def test_star_disabled_has_no_star_parameters_and_plain_sdpa():
    model = build(star_enabled=False)
    assert not any("star_proj" in key for key in model.state_dict())
    assert model.language_model.config._attn_implementation == "sdpa"
    out = star_logits(model, torch.tensor([[5, IMG, 6, IMG, 7]]), 2, torch.tensor([[[0.0, 6.0], [6.0, 0.0]]]))
    assert out.shape[1] == 3 + 2 * model.config.tokens_per_image


def test_zero_and_normal_star_init():
    zero = build()
    normal = build(star_init="normal", star_std=0.02)
    zero_weights = [layer.self_attn.star_proj.weight for layer in zero.language_model.layers]
    normal_weights = [layer.self_attn.star_proj.weight for layer in normal.language_model.layers]
    assert all(torch.count_nonzero(w) == 0 for w in zero_weights)
    assert all(0 < w.abs().max() < 0.2 for w in normal_weights)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            {"input_ids": torch.tensor([[5, IMG, 6, IMG]]), "pixel_values": torch.randn(1, 3, 56, 56)},
            "2 image placeholders.*1 images",
        ),
        (
            {"input_ids": torch.tensor([[5, IMG, 6]]), "pixel_values": torch.randn(2, 3, 56, 56)},
            "1 image placeholders.*2 images",
        ),
        ({"input_ids": torch.tensor([[5, IMG, 6]])}, "neither pixel_values nor image_features"),
        (
            {
                "input_ids": torch.tensor([[5, IMG, 6, IMG]]),
                "pixel_values": torch.randn(2, 3, 56, 56),
                "node_distances": torch.zeros(1, 3, 3),
            },
            "3x3 per row.*at most 2 image placeholders",
        ),
        (
            {"input_ids": torch.tensor([[5, IMG]]), "image_features": torch.randn(1, 4, 64)},
            r"image_features must be \(N, 10, 64\)",
        ),
        ({"input_ids": torch.tensor([[5, 6]]), "node_distances": torch.zeros(1, 1, 1)}, "no image placeholders"),
        (
            {"input_ids": torch.tensor([[5, IMG, IMG]]), "pixel_values": torch.randn(2, 3, 56, 56)},
            "holds 2 node images but node_distances is None",
        ),
    ],
)
def test_count_mismatches_raise(kwargs, message):
    model = build()
    with pytest.raises(ValueError, match=message):
        model(**kwargs)


def test_save_pretrained_round_trip_safetensors(tmp_path):
    model = build(star_init="normal", star_std=0.3)
    model.save_pretrained(tmp_path)
    assert (tmp_path / "model.safetensors").is_file()
    assert AutoConfig.from_pretrained(tmp_path).model_type == "tagavlm"
    reloaded = AutoModelForImageTextToText.from_pretrained(tmp_path).eval()
    assert isinstance(reloaded, TagaVLMForConditionalGeneration)
    batch = batch_of_three(56)
    with torch.no_grad():
        assert torch.equal(model(**batch).logits, reloaded(**batch).logits)


def greedy_without_cache(model, batch, steps):
    input_ids, attention_mask = batch["input_ids"], batch["attention_mask"]
    for _ in range(steps):
        with torch.no_grad():
            logits = model(
                input_ids=input_ids,
                attention_mask=attention_mask,
                pixel_values=batch["pixel_values"],
                node_distances=batch["node_distances"],
                use_cache=False,
            ).logits
        next_token = logits[:, -1].argmax(-1, keepdim=True)  # (B, 1)
        input_ids = torch.cat([input_ids, next_token], dim=-1)
        attention_mask = torch.cat([attention_mask, torch.ones_like(next_token)], dim=-1)
    return input_ids[:, batch["input_ids"].shape[1]:]


def test_generate_with_cache_matches_uncached_greedy_loop():
    model = build(star_init="normal", star_std=0.5)
    batch = batch_of_three(56)
    steps = 6
    expected = greedy_without_cache(model, batch, steps)
    with torch.no_grad():
        generated = model.generate(
            **batch, max_new_tokens=steps, min_new_tokens=steps, do_sample=False, pad_token_id=PAD_ID
        )
    assert torch.equal(generated[:, batch["input_ids"].shape[1]:], expected)


def test_gradients_reach_star_projector_and_not_frozen_vision():
    model = build(star_init="normal", star_std=0.1).train()
    model.activation_checkpointing_enable()
    batch = batch_of_three(56)
    labels = batch["input_ids"].masked_fill(batch["input_ids"] == IMG, -100)
    model(**batch, labels=labels).loss.backward()
    star_grad = model.language_model.layers[0].self_attn.star_proj.weight.grad
    assert star_grad is not None and star_grad.abs().sum() > 0
    assert model.model.multi_modal_projector.linear_1.weight.grad is not None
    assert all(p.grad is None and not p.requires_grad for p in model.vision_tower.parameters())


# --- processing -------------------------------------------------------------------------------
from PIL import Image  # noqa: E402

from tagavlm_plugin.presets import tiny_tokenizer  # noqa: E402
from tagavlm_plugin.processing import TagaVLMImageProcessor, TagaVLMProcessor, expand_to_square  # noqa: E402


def test_expand_to_square_centres_on_the_mean_colour():
    image = Image.new("RGB", (6, 2), (255, 0, 0))
    square = expand_to_square(image, (127, 127, 127))
    assert square.size == (6, 6)
    assert square.getpixel((0, 0)) == (127, 127, 127) and square.getpixel((0, 5)) == (127, 127, 127)
    assert square.getpixel((3, 2)) == (255, 0, 0) and square.getpixel((3, 3)) == (255, 0, 0)
    assert square.getpixel((3, 1)) == (127, 127, 127) and square.getpixel((3, 4)) == (127, 127, 127)


def test_image_processor_pads_resizes_and_normalises():
    processor = TagaVLMImageProcessor(image_size=8)
    pixels = processor([Image.new("RGB", (16, 4), (255, 255, 255)), Image.new("RGB", (3, 3), (0, 0, 0))])
    assert pixels.shape == (2, 3, 8, 8) and pixels.dtype == torch.float32
    assert torch.allclose(pixels[0, :, 0, 0], torch.full((3,), (127 / 255 - 0.5) / 0.5))  # padding
    assert (pixels[0, :, 4, 4] > 0.9).all()  # white centre row (bicubic blends the edge a little)
    assert torch.allclose(pixels[1], -torch.ones(3, 8, 8))  # black everywhere


def test_processor_one_placeholder_per_image_left_padding_row_major_pixels():
    config = tiny_config()
    processor = TagaVLMProcessor.from_model_config(tiny_tokenizer(), config)
    red, green, blue = (Image.new("RGB", (5, 5), colour) for colour in [(255, 0, 0), (0, 255, 0), (0, 0, 255)])
    batch = processor(["ab<image>c<image>d", "x<image>"], [[red, green], [blue]])
    ids, mask = batch["input_ids"], batch["attention_mask"]
    assert (ids == config.image_token_id).sum(-1).tolist() == [2, 1]
    assert mask[0].all() and mask[1, 0] == 0 and mask[1, -1] == 1  # left padding
    assert batch["pixel_values"].shape == (3, 3, 56, 56)
    assert batch["pixel_values"][2, 2].mean() > 0.9 and batch["pixel_values"][0, 0].mean() > 0.9  # blue last, red first
    with torch.no_grad():
        out = build()(**batch, node_distances=torch.zeros(2, 2, 2))
    assert out.logits.shape[1] == ids.shape[1] + 2 * (config.tokens_per_image - 1)
    right = TagaVLMProcessor.from_model_config(tiny_tokenizer(), config, padding_side="right")
    assert right(["a", "abc"])["attention_mask"][0].tolist() == [1, 0, 0]
    with pytest.raises(ValueError, match="text 0 has 2 <image> markers but 1 images"):
        processor(["<image><image>"], [[red]])
