"""Tiny, randomly initialised model configs for tests and examples (no download, CPU seconds).

``tiny_config()`` keeps the structure of the real model (SigLIP with one layer dropped, bilinear
pooling with stride 3 plus an ``image_newline``, GQA Qwen2 with STAR in every layer) at toy sizes:
a 56 px image with 7 px patches gives an 8x8 grid, pooled with stride 3 to ceil(8/3) = 3x3, so
3*3 + 1 = 10 visual tokens per image, and the ceil rounding of LLaVA-NeXT is exercised.
"""
from __future__ import annotations

from typing import Any

from transformers import Qwen2Config, SiglipVisionConfig

from .configuration import TagaVLMConfig

TINY_VOCAB_SIZE = 320
"""Vocabulary of the tiny LLM; the image placeholder is its last id."""
TINY_IMAGE_TOKEN_ID = TINY_VOCAB_SIZE - 1
"""``<image>`` placeholder id of the tiny config."""

TINY_VISION: dict[str, Any] = {
    "hidden_size": 32,
    "intermediate_size": 64,
    "num_hidden_layers": 3,
    "num_attention_heads": 4,
    "image_size": 56,
    "patch_size": 7,
    "vision_use_head": False,
}
"""Tiny SigLIP: 8x8 patch grid, 3 layers of which the last is dropped (``vision_feature_layer=-2``)."""

TINY_TEXT: dict[str, Any] = {
    "vocab_size": TINY_VOCAB_SIZE,
    "hidden_size": 64,
    "intermediate_size": 128,
    "num_hidden_layers": 2,
    "num_attention_heads": 4,
    "num_key_value_heads": 2,
    "max_position_embeddings": 1024,
    "tie_word_embeddings": False,
    "rms_norm_eps": 1e-6,
    "initializer_range": 0.1,
}
"""Tiny Qwen2 with grouped-query attention (4 query heads, 2 key/value heads); init std 0.1 so logits
are O(1) and equivalence tests are sensitive."""


def tiny_config(
    *, vision: dict[str, Any] | None = None, text: dict[str, Any] | None = None, **overrides: Any
) -> TagaVLMConfig:
    """A tiny ``TagaVLMConfig``.

    ``vision`` / ``text`` update the SigLIP / Qwen2 sub-config fields (e.g. ``text={"num_hidden_layers": 3}``);
    other keyword arguments are ``TagaVLMConfig`` fields (e.g. ``pool_stride=2``, ``star_init="normal"``).
    """
    vision_fields = {**TINY_VISION, **(vision or {})}
    text_fields = {**TINY_TEXT, **(text or {})}
    top: dict[str, Any] = {"image_token_id": TINY_IMAGE_TOKEN_ID, **overrides}
    return TagaVLMConfig(
        vision_config=SiglipVisionConfig(**vision_fields), text_config=Qwen2Config(**text_fields), **top
    )


__all__ = ["tiny_config", "TINY_IMAGE_TOKEN_ID", "TINY_VOCAB_SIZE"]
