"""Inputs for ``TagaVLMForConditionalGeneration``: image preprocessing and prompt tokenisation.

Images follow LLaVA-OneVision / the authors' ``image_aspect_ratio="pad"`` path: pad to a square
with the SigLIP mean colour (centred), resize to ``image_size`` (bicubic), scale to [0, 1] and
normalise with the SigLIP mean/std. Text: every ``<image>`` in a prompt becomes ONE
``image_token_id`` (the model expands it), so prompts stay short and tokenisation never depends on
whether the tokenizer knows ``<image>``. ``pixel_values`` hold all images of the batch in row-major
order of appearance, the order in which the model consumes them.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from PIL import Image

from .constants import IMAGE_PLACEHOLDER

SIGLIP_MEAN = (0.5, 0.5, 0.5)
"""SigLIP normalisation mean (also the padding colour, as LLaVA's ``expand2square``)."""
SIGLIP_STD = (0.5, 0.5, 0.5)
"""SigLIP normalisation std."""
MAX_PIXEL_VALUE = 255
"""8-bit channel range."""
PADDING_SIDES = ("left", "right")


def expand_to_square(image: Image.Image, fill: tuple[int, int, int]) -> Image.Image:
    """Pad the shorter side symmetrically with ``fill`` (LLaVA ``expand2square``; offset floors)."""
    width, height = image.size
    if width == height:
        return image
    side = max(width, height)
    canvas = Image.new(image.mode, (side, side), fill)
    canvas.paste(image, ((side - width) // 2, (side - height) // 2))
    return canvas


@dataclass(frozen=True)
class TagaVLMImageProcessor:
    """PIL images -> ``pixel_values`` (N, 3, image_size, image_size) float32."""

    image_size: int = 384
    """Side of the square SigLIP input (384 for so400m-patch14-384)."""
    mean: tuple[float, float, float] = SIGLIP_MEAN
    std: tuple[float, float, float] = SIGLIP_STD
    pad_to_square: bool = True
    """False = plain resize (distorts aspect ratio); True = the released model's behaviour."""
    resample: int = Image.Resampling.BICUBIC

    def __post_init__(self) -> None:
        if self.image_size < 1:
            raise ValueError(f"TagaVLMImageProcessor.image_size={self.image_size}; expected >= 1")
        if len(self.mean) != 3 or len(self.std) != 3 or min(self.std) <= 0:
            raise ValueError(
                f"TagaVLMImageProcessor mean/std must be 3 values with std > 0, got {self.mean}/{self.std}"
            )

    @property
    def fill_colour(self) -> tuple[int, int, int]:
        """Padding colour = the mean in 8-bit, truncated like LLaVA (0.5 -> 127)."""
        return tuple(int(channel * MAX_PIXEL_VALUE) for channel in self.mean)  # type: ignore[return-value]

    def preprocess_one(self, image: Image.Image) -> torch.Tensor:
        """One image -> (3, S, S)."""
        if not isinstance(image, Image.Image):
            raise TypeError(f"expected a PIL.Image, got {type(image).__name__}")
        image = image.convert("RGB")
        if self.pad_to_square:
            image = expand_to_square(image, self.fill_colour)
        image = image.resize((self.image_size, self.image_size), resample=self.resample)
        array = np.asarray(image, dtype=np.float32) / MAX_PIXEL_VALUE  # (S, S, 3) in [0, 1]
        array = (array - np.asarray(self.mean, dtype=np.float32)) / np.asarray(self.std, dtype=np.float32)
        return torch.from_numpy(array).permute(2, 0, 1).contiguous()  # (3, S, S)

    def __call__(self, images: Sequence[Image.Image]) -> torch.Tensor:
        """Images -> (N, 3, S, S); an empty list gives (0, 3, S, S)."""
        if len(images) == 0:
            return torch.zeros(0, 3, self.image_size, self.image_size)
        return torch.stack([self.preprocess_one(image) for image in images])  # (N, 3, S, S)


@dataclass
class TagaVLMProcessor:
    """Prompts with ``<image>`` markers + their images -> model inputs.

    ``tokenizer`` is any Hugging Face tokenizer (its ``encode`` is called per text chunk without special
    tokens); ``image_token_id`` must be the model's ``config.image_token_id``.
    """

    tokenizer: Any
    image_token_id: int
    image_processor: TagaVLMImageProcessor = field(default_factory=TagaVLMImageProcessor)
    padding_side: str = "left"
    """``left`` for generation / last-token scoring, ``right`` for training."""
    pad_token_id: int | None = None
    """Defaults to the tokenizer's pad (then eos) token id."""
    image_placeholder: str = IMAGE_PLACEHOLDER

    def __post_init__(self) -> None:
        if self.padding_side not in PADDING_SIDES:
            raise ValueError(f"TagaVLMProcessor.padding_side={self.padding_side!r}; expected one of {PADDING_SIDES}")
        if self.pad_token_id is None:
            pad = getattr(self.tokenizer, "pad_token_id", None)
            self.pad_token_id = pad if pad is not None else getattr(self.tokenizer, "eos_token_id", None)
        if self.pad_token_id is None:
            raise ValueError("the tokenizer has no pad or eos token; pass TagaVLMProcessor(pad_token_id=...)")

    @classmethod
    def from_model_config(cls, tokenizer: Any, config: Any, **kwargs: Any) -> "TagaVLMProcessor":
        """Processor matching a ``TagaVLMConfig`` (image size and placeholder id)."""
        image_processor = TagaVLMImageProcessor(image_size=config.vision_config.image_size)
        return cls(tokenizer=tokenizer, image_token_id=config.image_token_id, image_processor=image_processor, **kwargs)

    def encode_text(self, text: str) -> list[int]:
        """Token ids of one prompt, ONE ``image_token_id`` per ``<image>``."""
        ids: list[int] = []
        for index, chunk in enumerate(text.split(self.image_placeholder)):
            if index > 0:
                ids.append(self.image_token_id)
            if chunk:
                ids.extend(self.tokenizer.encode(chunk, add_special_tokens=False))
        return ids

    def __call__(
        self,
        texts: str | Sequence[str],
        images: Sequence[Sequence[Image.Image]] | Sequence[Image.Image] | None = None,
    ) -> dict[str, torch.Tensor]:
        """``texts`` (one or a batch) and per-text image lists -> ``input_ids`` (B, L), ``attention_mask``
        (B, L) and, when there are images, ``pixel_values`` (N, 3, S, S) in row-major order."""
        if isinstance(texts, str):
            texts = [texts]
            if images is not None and (len(images) == 0 or isinstance(images[0], Image.Image)):
                images = [images]  # type: ignore[list-item]
        per_text_images: list[Sequence[Image.Image]] = [[] for _ in texts] if images is None else list(images)  # type: ignore[arg-type]
        if len(per_text_images) != len(texts):
            raise ValueError(f"got {len(texts)} texts but {len(per_text_images)} image lists")
        rows: list[list[int]] = []
        for row, (text, row_images) in enumerate(zip(texts, per_text_images)):
            markers = text.count(self.image_placeholder)
            if markers != len(row_images):
                raise ValueError(
                    f"text {row} has {markers} {self.image_placeholder} markers but {len(row_images)} images"
                )
            rows.append(self.encode_text(text))
        width = max(len(ids) for ids in rows)
        input_ids = torch.full((len(rows), width), int(self.pad_token_id), dtype=torch.long)  # (B, L)
        attention_mask = torch.zeros((len(rows), width), dtype=torch.long)  # (B, L)
        for row, ids in enumerate(rows):
            span = slice(width - len(ids), width) if self.padding_side == "left" else slice(0, len(ids))
            input_ids[row, span] = torch.tensor(ids, dtype=torch.long)
            attention_mask[row, span] = 1
        batch = {"input_ids": input_ids, "attention_mask": attention_mask}
        flat_images = [image for row_images in per_text_images for image in row_images]
        if flat_images:
            batch["pixel_values"] = self.image_processor(flat_images)  # (N, 3, S, S)
        return batch


__all__ = ["TagaVLMImageProcessor", "TagaVLMProcessor", "expand_to_square", "IMAGE_PLACEHOLDER"]
