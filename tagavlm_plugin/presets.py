"""Tiny, randomly initialised model configs for tests and examples (no download, CPU seconds).

``tiny_config()`` keeps the structure of the real model (SigLIP with one layer dropped, bilinear
pooling with stride 3 plus an ``image_newline``, GQA Qwen2 with STAR in every layer) at toy sizes:
a 56 px image with 7 px patches gives an 8x8 grid, pooled with stride 3 to ceil(8/3) = 3x3, so
3*3 + 1 = 10 visual tokens per image, and the ceil rounding of LLaVA-NeXT is exercised.
"""
from __future__ import annotations

from typing import Any

from transformers import PreTrainedTokenizerFast, Qwen2Config, SiglipVisionConfig

from .configuration import TagaVLMConfig

TINY_VOCAB_SIZE = 320
"""Vocabulary of the tiny LLM; the image placeholder is its last id."""
TINY_IMAGE_TOKEN_ID = TINY_VOCAB_SIZE - 1
"""``<image>`` placeholder id of the tiny config."""

NUM_BYTE_TOKENS = 256
"""Byte-level vocabulary of the tiny tokenizer: any text encodes, one id per UTF-8 byte."""
TINY_SPECIAL_TOKENS = {
    "<|endoftext|>": NUM_BYTE_TOKENS, "<|im_start|>": NUM_BYTE_TOKENS + 1, "<|im_end|>": NUM_BYTE_TOKENS + 2,
}
"""Qwen2-style specials of the tiny tokenizer (pad = eos = ``<|endoftext|>``)."""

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


def tiny_tokenizer() -> PreTrainedTokenizerFast:
    """A byte-level tokenizer for ``tiny_config()`` models: ids 0..255 are the 256 byte symbols, then the Qwen2
    ChatML specials, and ``<image>`` = ``TINY_IMAGE_TOKEN_ID``. No merges, so it needs no files."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers

    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    vocab = {symbol: index for index, symbol in enumerate(alphabet)}
    backend = Tokenizer(models.BPE(vocab=vocab, merges=[]))
    backend.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False, use_regex=False)
    backend.decoder = decoders.ByteLevel()
    tokenizer = PreTrainedTokenizerFast(tokenizer_object=backend)
    specials = [*TINY_SPECIAL_TOKENS, "<image>"]
    ids = {**TINY_SPECIAL_TOKENS, "<image>": TINY_IMAGE_TOKEN_ID}
    # Fill the gap up to the image id so every special lands on its fixed id.
    first_filler = NUM_BYTE_TOKENS + len(TINY_SPECIAL_TOKENS)
    fillers = [f"<|unused_{index}|>" for index in range(first_filler, TINY_IMAGE_TOKEN_ID)]
    tokenizer.add_special_tokens({"additional_special_tokens": [*specials[:-1], *fillers, "<image>"]})
    tokenizer.pad_token = tokenizer.eos_token = "<|endoftext|>"
    for token, expected in ids.items():
        actual = tokenizer.convert_tokens_to_ids(token)
        if actual != expected:
            raise RuntimeError(f"tiny tokenizer put {token} at id {actual}, expected {expected}")
    return tokenizer


__all__ = ["tiny_config", "tiny_tokenizer", "TINY_IMAGE_TOKEN_ID", "TINY_VOCAB_SIZE"]
