"""Batching SAP examples: token ids, loss mask, node images and node distances.

The prompt and the answer are tokenised separately with the model's
:class:`~tagavlm_plugin.processing.TagaVLMProcessor` (one ``image_token_id`` per ``<image>``) and
concatenated, which is how the agent scores an answer continuation after the prompt. Rows are
**left-padded**: the model expands each placeholder into its visual
tokens and left-pads the expanded rows again (``modeling.TagaVLMModel.expand_inputs``), so every
row — short or long — ends at the last position and the answer of every row sits in the last
``answer_width`` positions. The recipe uses that to compute logits only there
(``logits_to_keep``): a 152K-entry vocabulary times a few thousand prompt positions would
otherwise dominate activation memory for nothing.

Labels are ``IGNORE_INDEX`` everywhere except the answer tokens and the closing ``<|im_end|>``.
``node_distances`` is (B, K, K) with K the most images in any row of the batch, zero-padded.

A grounding example (REVERIE) is a row like any other, trained with the same loss on its answer
tokens: its images are the object crops (:func:`tagavlm_plugin.grounding.object_image`, cut from the
same image store's views), and its distance block stays all zeros, so STAR adds no bias in that row
(objects have no spatial relation on the map), as in the agent's grounding step. Navigation rows
are built exactly as before grounding samples existed.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import numpy as np
import torch
from PIL import Image

from ..grounding import object_image
from ..image_stores import ImageStore, node_image
from ..modeling import IGNORE_INDEX
from ..processing import TagaVLMProcessor
from .dataset import Example, GroundingExample


@dataclass
class SapBatch:
    """Model inputs of one micro-batch plus the loss bookkeeping."""

    input_ids: torch.LongTensor  # (B, L) left-padded
    attention_mask: torch.LongTensor  # (B, L)
    labels: torch.LongTensor  # (B, L) IGNORE_INDEX except answer + <|im_end|>
    pixel_values: torch.Tensor  # (N, 3, S, S), node images (object crops in grounding rows) of all rows, row-major
    node_distances: torch.Tensor  # (B, K, K) metres, zero-padded (all zero in grounding rows)
    answer_width: int
    """Longest answer (tokens, ``<|im_end|>`` included): the answers all lie in the last ``answer_width`` positions."""
    num_target_tokens: int
    """Supervised tokens in the batch (the cross-entropy denominator's share of this micro-batch)."""
    instr_ids: list[str]
    steps: list[int]

    def model_inputs(self, device: torch.device | str | None = None) -> dict[str, Any]:
        """Keyword arguments of ``TagaVLMForConditionalGeneration.forward`` (labels excluded)."""
        return {
            "input_ids": self.input_ids.to(device),
            "attention_mask": self.attention_mask.to(device),
            "pixel_values": self.pixel_values.to(device),
            "node_distances": self.node_distances.to(device),
        }


class SapCollator:
    """Turn lists of :class:`SapExample` / :class:`GroundingExample` into :class:`SapBatch` (callable, picklable)."""

    def __init__(self, processor: TagaVLMProcessor, image_store: ImageStore, tokens_per_image: int,
                 max_length: int) -> None:
        self.processor = processor
        self.image_store = image_store
        self.image_token_id = int(processor.image_token_id)
        self.tokens_per_image = int(tokens_per_image)
        self.max_length = int(max_length)

    @classmethod
    def for_model(cls, tokenizer: Any, model_config: Any, image_store: ImageStore, max_length: int) -> "SapCollator":
        """The collator matching a ``TagaVLMConfig`` (image size, placeholder id, tokens per image)."""
        processor = TagaVLMProcessor.from_model_config(tokenizer, model_config)
        return cls(processor, image_store, model_config.tokens_per_image, max_length)

    def encode(self, example: Example) -> tuple[list[int], list[int]]:
        """(prompt ids, answer ids) of one example; ValueError naming the sample when it is wrong."""
        prompt_ids = self.processor.encode_text(example.prompt.text)
        answer_ids = self.processor.encode_text(example.answer)
        grounding = isinstance(example, GroundingExample)
        where = f"{'grounding sample' if grounding else 'sample'} {example.sample.instr_id} step {example.sample.step}"
        images = sum(1 for t in prompt_ids if t == self.image_token_id)
        if images != example.num_images:
            raise ValueError(
                f"{where}: the prompt tokenises to {images} image tokens (id {self.image_token_id}) for "
                f"{example.num_images} {'objects' if grounding else 'nodes'} "
                "(does the instruction tokenise to the image id?)"
            )
        if self.image_token_id in answer_ids:
            raise ValueError(f"{where}: the answer {example.answer!r} contains an image token")
        expanded = len(prompt_ids) + len(answer_ids) + images * (self.tokens_per_image - 1)
        if expanded > self.max_length:
            raise ValueError(
                f"{where}: {expanded} tokens with visual tokens expanded exceeds data.max_length={self.max_length}"
            )
        return prompt_ids, answer_ids

    def images(self, example: Example) -> list[Image.Image]:
        """The images of one row in placeholder order: node images, or a grounding row's object crops."""
        if isinstance(example, GroundingExample):
            return [object_image(self.image_store, example.scan, obj) for obj in example.prompt.objects]
        return [node_image(self.image_store, example.scan, node.image) for node in example.prompt.nodes]

    def __call__(self, examples: Sequence[Example]) -> SapBatch:
        if not examples:
            raise ValueError("SapCollator: empty batch")
        encoded = [self.encode(ex) for ex in examples]
        rows = [p + a for p, a in encoded]
        width = max(len(r) for r in rows)
        pad = int(self.processor.pad_token_id)
        batch_size = len(examples)
        input_ids = torch.full((batch_size, width), pad, dtype=torch.long)  # (B, L)
        attention_mask = torch.zeros((batch_size, width), dtype=torch.long)  # (B, L)
        labels = torch.full((batch_size, width), IGNORE_INDEX, dtype=torch.long)  # (B, L)
        for b, ((prompt_ids, answer_ids), row) in enumerate(zip(encoded, rows)):
            start = width - len(row)  # left padding
            input_ids[b, start:] = torch.tensor(row, dtype=torch.long)
            attention_mask[b, start:] = 1
            labels[b, width - len(answer_ids):] = torch.tensor(answer_ids, dtype=torch.long)

        most_nodes = max(ex.num_images for ex in examples)
        node_distances = torch.zeros((batch_size, most_nodes, most_nodes), dtype=torch.float32)  # (B, K, K)
        images: list[Image.Image] = []
        for b, ex in enumerate(examples):
            if not isinstance(ex, GroundingExample):  # a grounding row keeps zeros: no STAR bias
                dist = np.asarray(ex.prompt.node_distances, dtype=np.float32)  # (N_b, N_b)
                node_distances[b, : dist.shape[0], : dist.shape[1]] = torch.from_numpy(dist)
            images.extend(self.images(ex))
        pixel_values = self.processor.image_processor(images)  # (N, 3, S, S)
        if pixel_values.shape[0] != len(images):
            raise ValueError(f"image processor returned {pixel_values.shape[0]} images for {len(images)} inputs")
        return SapBatch(
            input_ids=input_ids,
            attention_mask=attention_mask,
            labels=labels,
            pixel_values=pixel_values,
            node_distances=node_distances,
            answer_width=max(len(a) for _, a in encoded),
            num_target_tokens=sum(len(a) for _, a in encoded),
            instr_ids=[ex.sample.instr_id for ex in examples],
            steps=[ex.sample.step for ex in examples],
        )
