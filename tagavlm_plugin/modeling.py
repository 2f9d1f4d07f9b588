"""TagaVLM as a transformers model: SigLIP -> mlp2x_gelu projector -> 2-D pooling + image_newline
-> Qwen2 with STAR-Att in every layer.

The prompt carries ONE ``config.image_token_id`` placeholder per node image. ``forward`` replaces
each placeholder by ``config.tokens_per_image`` visual tokens (82 by default), expands the attention
mask and labels to match, and builds ``node_index`` (B, L') itself: the i-th placeholder of row b is
node column i of ``node_distances[b]``. ``node_index`` and ``node_distances`` travel as forward
kwargs down to the registered STAR attention function (``star_attention.py``); the language model
is the stock ``Qwen2Model``, so with zero STAR weights the model is the base VLM bit for bit.

Rows whose expanded lengths differ are left-padded (so batched generation works); position ids
are always derived from the (expanded) attention mask, i.e. left padding never shifts RoPE.
Module names mirror transformers' ``LlavaOnevisionForConditionalGeneration`` (``model.vision_tower``,
``model.multi_modal_projector.linear_{1,2}``, ``model.image_newline``, ``model.language_model``,
``lm_head``), which keeps checkpoint conversion a renaming exercise.
"""
from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from torch import nn
from transformers import (
    AutoConfig,
    AutoModel,
    AutoModelForImageTextToText,
    GenerationMixin,
    PreTrainedModel,
    Qwen2Model,
    SiglipVisionModel,
)
from transformers import initialization as hf_init
from transformers.activations import ACT2FN
from transformers.cache_utils import Cache
from transformers.modeling_outputs import BaseModelOutputWithPast, CausalLMOutputWithPast
from transformers.utils.deprecation import deprecate_kwarg

from .configuration import TagaVLMConfig
from .star_attention import TEXT_NODE, StarProjection, add_star_parameters, register_star_attention

IGNORE_INDEX = -100
"""Label value ignored by the cross-entropy (visual tokens, padding, prompt)."""
GENERATION_PREFILL_ONLY_INPUTS = ("pixel_values", "image_features", "node_distances")
"""Inputs that describe the prompt's images: used by the prefill step only (decoded tokens are text)."""


@dataclass
class TagaVLMModelOutputWithPast(BaseModelOutputWithPast):
    """Language-model outputs plus the expanded sequence bookkeeping.

    attention_mask (B, L'): the attention mask after placeholder expansion (None if not built).
    node_index (B, L'): node column of each token, ``TEXT_NODE`` for text.
    labels (B, L'): the labels after expansion (``-100`` on visual tokens).
    """

    attention_mask: torch.LongTensor | None = None
    node_index: torch.LongTensor | None = None
    labels: torch.LongTensor | None = None


@dataclass
class TagaVLMCausalLMOutputWithPast(CausalLMOutputWithPast):
    """``CausalLMOutputWithPast`` plus the expanded ``attention_mask`` / ``node_index`` / ``labels``.

    ``generate`` uses the expanded mask to continue decoding against a cache that holds L' tokens.
    """

    attention_mask: torch.LongTensor | None = None
    node_index: torch.LongTensor | None = None
    labels: torch.LongTensor | None = None


@dataclass
class ExpandedInputs:
    """The prompt after each image placeholder became ``tokens_per_image`` visual tokens."""

    inputs_embeds: torch.Tensor  # (B, L', H)
    attention_mask: torch.LongTensor  # (B, L')
    node_index: torch.LongTensor  # (B, L')
    labels: torch.LongTensor | None  # (B, L')


class TagaVLMMultiModalProjector(nn.Module):
    """``mlp2x_gelu``: Linear(vision_hidden -> H), GELU, Linear(H -> H)."""

    def __init__(self, vision_hidden_size: int, text_hidden_size: int) -> None:
        super().__init__()
        self.linear_1 = nn.Linear(vision_hidden_size, text_hidden_size, bias=True)
        self.act = ACT2FN["gelu"]
        self.linear_2 = nn.Linear(text_hidden_size, text_hidden_size, bias=True)

    def forward(self, image_features: torch.Tensor) -> torch.Tensor:
        return self.linear_2(self.act(self.linear_1(image_features)))


def pool_patch_grid(features: torch.Tensor, grid: int, stride: int, mode: str) -> torch.Tensor:
    """2-D pool a flattened square patch grid, as LLaVA-NeXT ``get_2dPool``.

    features (N, grid*grid, C) -> (N, G*G, C); ``bilinear`` interpolates to ceil(grid / stride),
    ``average`` / ``max`` use non-overlapping windows (floor).
    """
    if stride == 1:
        return features
    num_images, num_patches, channels = features.shape
    if num_patches != grid * grid:
        raise ValueError(f"expected {grid}x{grid}={grid * grid} patch features per image, got {num_patches}")
    image_grid = features.view(num_images, grid, grid, channels).permute(0, 3, 1, 2)  # (N, C, grid, grid)
    if mode == "bilinear":
        side = math.ceil(grid / stride)
        pooled = nn.functional.interpolate(image_grid, size=[side, side], mode="bilinear")  # (N, C, G, G)
    elif mode == "average":
        pooled = nn.functional.avg_pool2d(image_grid, stride)
    elif mode == "max":
        pooled = nn.functional.max_pool2d(image_grid, stride)
    else:
        raise ValueError(f"unknown pool mode {mode!r}")
    return pooled.permute(0, 2, 3, 1).reshape(num_images, -1, channels)  # (N, G*G, C)


def position_ids_from_mask(attention_mask: torch.Tensor, query_length: int) -> torch.LongTensor:
    """RoPE positions that skip padding: ``cumsum(mask) - 1`` of the last ``query_length`` tokens."""
    positions = attention_mask.long().cumsum(-1) - 1  # (B, L_total)
    positions = positions.masked_fill(attention_mask == 0, 0)
    return positions[:, -query_length:]


def _vision_tower_config(config: TagaVLMConfig):
    """The SigLIP config of the layers actually used (up to ``vision_feature_layer``), no pooling head."""
    vision_config = copy.deepcopy(config.vision_config)
    vision_config.num_hidden_layers = config.num_vision_layers_kept
    vision_config.vision_use_head = False
    return vision_config


class TagaVLMPreTrainedModel(PreTrainedModel):
    """Shared init and flags. STAR projections are re-initialised from their own rule, never from the
    generic N(0, initializer_range) used for ordinary ``nn.Linear`` layers."""

    config: TagaVLMConfig
    config_class = TagaVLMConfig
    base_model_prefix = "model"
    input_modalities = ("image", "text")
    supports_gradient_checkpointing = True
    _no_split_modules = ["Qwen2DecoderLayer", "SiglipEncoderLayer"]
    _supports_sdpa = True
    _supports_attention_backend = True

    def _init_weights(self, module: nn.Module) -> None:
        super()._init_weights(module)
        if isinstance(module, TagaVLMModel) and module.image_newline is not None:
            embed_std = 1 / math.sqrt(self.config.text_config.hidden_size)
            hf_init.normal_(module.image_newline, mean=0.0, std=embed_std)  # skips loaded tensors

    def initialize_weights(self) -> None:
        # The language model is a nested PreTrainedModel whose generic init would draw STAR weights from
        # N(0, 0.02); remember which STAR projections were not loaded and restore their own init after.
        pending = [
            module
            for module in self.modules()
            if isinstance(module, StarProjection)
            and not getattr(module.weight, "_is_hf_initialized", False)
        ]
        super().initialize_weights()
        with torch.no_grad():
            for module in pending:
                module.reset_parameters()


class TagaVLMModel(TagaVLMPreTrainedModel):
    """Vision tower + projector + pooling + newline + the Qwen2 decoder (no LM head)."""

    def __init__(self, config: TagaVLMConfig) -> None:
        super().__init__(config)
        self.vision_tower = SiglipVisionModel(_vision_tower_config(config))
        # LLaVA-NeXT feeds the raw hidden state of the selected layer to the projector (no post-layernorm).
        self.vision_tower.post_layernorm = nn.Identity()
        if not config.vision_trainable:
            self.vision_tower.requires_grad_(False)
        hidden_size = config.text_config.hidden_size
        self.multi_modal_projector = TagaVLMMultiModalProjector(config.vision_config.hidden_size, hidden_size)
        if config.use_image_newline:
            self.image_newline = nn.Parameter(torch.randn(hidden_size) / math.sqrt(hidden_size))
        else:
            self.register_parameter("image_newline", None)

        text_config = copy.deepcopy(config.text_config)
        text_config._attn_implementation = config.attention_implementation
        if config.star_enabled:
            register_star_attention()
            self.language_model = Qwen2Model(text_config)
            add_star_parameters(self.language_model, init=config.star_init, std=config.star_std)
        else:
            self.language_model = Qwen2Model(text_config)
        self.post_init()

    def get_input_embeddings(self) -> nn.Module:
        return self.language_model.get_input_embeddings()

    def set_input_embeddings(self, value: nn.Module) -> None:
        self.language_model.set_input_embeddings(value)

    def encode_images(self, pixel_values: torch.Tensor, pool: bool = True) -> torch.Tensor:
        """pixel_values (N, 3, S, S) -> visual tokens (N, tokens_per_image, H).

        Order as LLaVA-NeXT ``encode_multimodals``: SigLIP (truncated) -> projector -> 2-D pooling,
        then the learned ``image_newline`` appended once per image. ``pool=False`` skips the pooling
        (N, unpooled_tokens_per_image, H): what the authors' code feeds for a prompt with one image.
        """
        config = self.config
        vision_dtype = self.vision_tower.embeddings.patch_embedding.weight.dtype
        patches = self.vision_tower(pixel_values.to(vision_dtype)).last_hidden_state  # (N, P*P, Dv)
        projected = self.multi_modal_projector(patches.to(self.multi_modal_projector.linear_1.weight.dtype))
        stride = config.pool_stride if pool else 1
        pooled = pool_patch_grid(projected, config.patch_grid, stride, config.pool_mode)  # (N, G*G, H)
        if self.image_newline is not None:
            newline = self.image_newline.to(pooled.dtype)[None, None, :].expand(pooled.shape[0], 1, -1)  # (N, 1, H)
            pooled = torch.cat([pooled, newline], dim=1)  # (N, G*G+1, H)
        return pooled

    def expand_inputs(
        self,
        input_ids: torch.LongTensor,
        image_features: torch.Tensor,
        attention_mask: torch.Tensor | None,
        labels: torch.LongTensor | None,
    ) -> ExpandedInputs:
        """Replace every placeholder of ``input_ids`` (B, L) by its ``image_features`` row (N, T, H).

        Rows are left-padded to the longest expanded row; ``node_index`` numbers each row's image
        blocks 0, 1, ... in order of appearance.
        """
        batch_size, length = input_ids.shape
        num_images, tokens_per_image, hidden_size = image_features.shape
        placeholder = input_ids == self.config.image_token_id  # (B, L)
        extra = placeholder.long() * (tokens_per_image - 1)  # (B, L) added tokens per position
        start = torch.arange(length, device=input_ids.device) + extra.cumsum(-1) - extra  # (B, L)
        row_length = length + extra.sum(-1)  # (B,)
        expanded_length = int(row_length.max())
        start = start + (expanded_length - row_length)[:, None]  # left padding

        text_embeds = self.get_input_embeddings()(input_ids)  # (B, L, H)
        embeds = text_embeds.new_zeros(batch_size, expanded_length, hidden_size)  # (B, L', H)
        text_rows, text_cols = (~placeholder).nonzero(as_tuple=True)
        text_dest = start[text_rows, text_cols]
        embeds = embeds.index_put((text_rows, text_dest), text_embeds[text_rows, text_cols])
        image_rows, image_cols = placeholder.nonzero(as_tuple=True)  # row-major = order of the images
        offsets = torch.arange(tokens_per_image, device=input_ids.device)
        image_dest = start[image_rows, image_cols][:, None] + offsets  # (N, T)
        image_rows_t = image_rows[:, None].expand(-1, tokens_per_image)  # (N, T)
        embeds = embeds.index_put((image_rows_t, image_dest), image_features.to(embeds.dtype))

        if attention_mask is None:
            attention_mask = torch.ones_like(input_ids)
        expanded_mask = attention_mask.new_zeros(batch_size, expanded_length)  # (B, L')
        expanded_mask[text_rows, text_dest] = attention_mask[text_rows, text_cols]
        expanded_mask[image_rows_t, image_dest] = attention_mask[image_rows, image_cols][:, None].expand(
            -1, tokens_per_image
        )

        node_index = torch.full_like(expanded_mask, TEXT_NODE, dtype=torch.long)  # (B, L')
        node_of_placeholder = placeholder.long().cumsum(-1) - 1  # (B, L) ordinal of each image in its row
        node_index[image_rows_t, image_dest] = node_of_placeholder[image_rows, image_cols][:, None].expand(
            -1, tokens_per_image
        )

        expanded_labels = None
        if labels is not None:
            if labels.shape != input_ids.shape:
                raise ValueError(f"labels shape {tuple(labels.shape)} != input_ids shape {tuple(input_ids.shape)}")
            expanded_labels = torch.full_like(expanded_mask, IGNORE_INDEX, dtype=labels.dtype)
            expanded_labels[text_rows, text_dest] = labels[text_rows, text_cols]
        return ExpandedInputs(embeds, expanded_mask, node_index, expanded_labels)

    def _check_counts(
        self, input_ids: torch.LongTensor, num_images: int, node_distances: torch.Tensor | None
    ) -> None:
        placeholders_per_row = (input_ids == self.config.image_token_id).sum(-1)  # (B,)
        total = int(placeholders_per_row.sum())
        if total != num_images:
            raise ValueError(
                f"input_ids hold {total} image placeholders (token id {self.config.image_token_id}, "
                f"per row {placeholders_per_row.tolist()}) but {num_images} images were given"
            )
        if node_distances is None:
            return
        if node_distances.dim() != 3 or node_distances.shape[1] != node_distances.shape[2]:
            raise ValueError(f"node_distances must be (B, K, K), got shape {tuple(node_distances.shape)}")
        if node_distances.shape[0] != input_ids.shape[0]:
            raise ValueError(
                f"node_distances has {node_distances.shape[0]} rows but input_ids has {input_ids.shape[0]}"
            )
        most = int(placeholders_per_row.max()) if placeholders_per_row.numel() else 0
        if node_distances.shape[1] != most:
            raise ValueError(
                f"node_distances is {node_distances.shape[1]}x{node_distances.shape[2]} per row but the rows "
                f"hold at most {most} image placeholders (per row {placeholders_per_row.tolist()}); "
                "K must equal the largest number of images in a row (zero-pad smaller rows)"
            )

    @deprecate_kwarg("past_key_values", "5.40.0", new_name="cache")
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Cache | None = None,
        inputs_embeds: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        image_features: torch.Tensor | None = None,
        node_distances: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        use_cache: bool | None = None,
        star_prompt_length: int | None = None,
        **kwargs,
    ) -> TagaVLMModelOutputWithPast:
        if (input_ids is None) == (inputs_embeds is None):
            raise ValueError("pass exactly one of input_ids or inputs_embeds")
        if pixel_values is not None and image_features is not None:
            raise ValueError("pass pixel_values or image_features, not both")
        node_index = None
        num_placeholders = 0 if input_ids is None else int((input_ids == self.config.image_token_id).sum())
        has_images = pixel_values is not None or image_features is not None
        if input_ids is None and has_images:
            raise ValueError("images need input_ids with placeholders; inputs_embeds cannot carry them")
        if num_placeholders or has_images:
            if not has_images:
                raise ValueError(
                    f"input_ids hold {num_placeholders} image placeholders but neither pixel_values nor "
                    "image_features were given"
                )
            if image_features is None:
                image_features = self.encode_images(pixel_values)
            allowed_tokens = (self.config.tokens_per_image, self.config.unpooled_tokens_per_image)
            if (
                image_features.dim() != 3
                or image_features.shape[1] not in allowed_tokens
                or image_features.shape[2] != self.config.text_config.hidden_size
            ):
                hidden = self.config.text_config.hidden_size
                raise ValueError(
                    f"image_features must be (N, {self.config.tokens_per_image}, {hidden}) (or (N, "
                    f"{self.config.unpooled_tokens_per_image}, {hidden}) unpooled), got {tuple(image_features.shape)}"
                )
            self._check_counts(input_ids, image_features.shape[0], node_distances)
            most_images = int((input_ids == self.config.image_token_id).sum(-1).max())
            if self.config.star_enabled and node_distances is None and most_images > 1:
                # Without distances STAR would silently do nothing: the model would not be TagaVLM.
                raise ValueError(
                    f"a row holds {most_images} node images but node_distances is None; STAR-Att needs the "
                    "(B, K, K) node distance matrix (pass zeros for images without a spatial relation)"
                )
            expanded = self.expand_inputs(input_ids, image_features, attention_mask, labels)
            inputs_embeds, attention_mask, node_index, labels = (
                expanded.inputs_embeds,
                expanded.attention_mask,
                expanded.node_index,
                expanded.labels,
            )
            if position_ids is not None and position_ids.shape[-1] != inputs_embeds.shape[1]:
                raise ValueError(
                    f"position_ids cover {position_ids.shape[-1]} tokens but the expanded prompt has "
                    f"{inputs_embeds.shape[1]}; leave position_ids out (they are derived from the mask)"
                )
            input_ids = None
        elif node_distances is not None:
            raise ValueError("node_distances given but input_ids hold no image placeholders")

        if inputs_embeds is None:
            inputs_embeds = self.get_input_embeddings()(input_ids)  # (B, L, H)
        if position_ids is None and attention_mask is not None:
            position_ids = position_ids_from_mask(attention_mask, inputs_embeds.shape[1])
        star_kwargs: dict = {}
        if self.config.star_enabled and node_index is not None and node_distances is not None:
            star_kwargs = {"node_index": node_index, "node_distances": node_distances}
        if self.config.star_enabled and star_prompt_length is not None:
            star_kwargs["star_prompt_length"] = int(star_prompt_length)
        outputs = self.language_model(
            inputs_embeds=inputs_embeds,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            use_cache=use_cache,
            **star_kwargs,
            **kwargs,
        )
        return TagaVLMModelOutputWithPast(
            last_hidden_state=outputs.last_hidden_state,
            cache=outputs.cache,
            hidden_states=outputs.hidden_states,
            attentions=outputs.attentions,
            attention_mask=attention_mask if node_index is not None else None,
            node_index=node_index,
            labels=labels,
        )


class TagaVLMForConditionalGeneration(TagaVLMPreTrainedModel, GenerationMixin):
    """TagaVLM with its LM head: ``forward`` for training / scoring, ``generate`` for free decoding."""

    _tied_weights_keys = {"lm_head.weight": "model.language_model.embed_tokens.weight"}

    def __init__(self, config: TagaVLMConfig) -> None:
        super().__init__(config)
        self.model = TagaVLMModel(config)
        self.lm_head = nn.Linear(config.text_config.hidden_size, config.text_config.vocab_size, bias=False)
        self.post_init()

    def get_input_embeddings(self) -> nn.Module:
        return self.model.get_input_embeddings()

    def set_input_embeddings(self, value: nn.Module) -> None:
        self.model.set_input_embeddings(value)

    def get_output_embeddings(self) -> nn.Module:
        return self.lm_head

    def set_output_embeddings(self, value: nn.Module) -> None:
        self.lm_head = value

    @property
    def language_model(self) -> Qwen2Model:
        return self.model.language_model

    @property
    def vision_tower(self) -> SiglipVisionModel:
        return self.model.vision_tower

    def encode_images(self, pixel_values: torch.Tensor, pool: bool = True) -> torch.Tensor:
        """pixel_values (N, 3, S, S) -> (N, tokens_per_image, H); cache these and pass ``image_features``.
        ``pool=False``: (N, unpooled_tokens_per_image, H), see :meth:`TagaVLMModel.encode_images`."""
        return self.model.encode_images(pixel_values, pool=pool)

    @deprecate_kwarg("past_key_values", "5.40.0", new_name="cache")
    def forward(
        self,
        input_ids: torch.LongTensor | None = None,
        attention_mask: torch.Tensor | None = None,
        position_ids: torch.LongTensor | None = None,
        cache: Cache | None = None,
        inputs_embeds: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        image_features: torch.Tensor | None = None,
        node_distances: torch.Tensor | None = None,
        labels: torch.LongTensor | None = None,
        use_cache: bool | None = None,
        logits_to_keep: int | torch.Tensor = 0,
        star_prompt_length: int | None = None,
        **kwargs,
    ) -> TagaVLMCausalLMOutputWithPast:
        r"""
        input_ids (B, L): prompt with one ``config.image_token_id`` per node image.
        pixel_values (N, 3, S, S) / image_features (N, T, H): the images of all rows, row-major order.
        node_distances (B, K, K): metres between the image nodes of each row (K = most images in a row).
        labels (B, L): targets on the unexpanded prompt; expanded with ``-100`` on visual tokens.
        star_prompt_length: the expanded prompt length L'; tokens at positions >= L' then get the
            authors' decode-time STAR bias (``star_attention``); None (default) = no such bias.
        Returned ``logits`` / ``attention_mask`` / ``labels`` are over the expanded sequence (B, L').
        """
        kwargs.pop("return_dict", None)
        outputs = self.model(
            input_ids=input_ids,
            attention_mask=attention_mask,
            position_ids=position_ids,
            cache=cache,
            inputs_embeds=inputs_embeds,
            pixel_values=pixel_values,
            image_features=image_features,
            node_distances=node_distances,
            labels=labels,
            use_cache=use_cache,
            star_prompt_length=star_prompt_length,
            **kwargs,
        )
        expanded_labels = outputs.labels
        hidden_states = outputs.last_hidden_state  # (B, L', H)
        slice_indices = slice(-logits_to_keep, None) if isinstance(logits_to_keep, int) else logits_to_keep
        logits = self.lm_head(hidden_states[:, slice_indices, :])  # (B, L'_kept, V)
        loss = None
        if expanded_labels is not None:
            loss = self.loss_function(
                logits=logits, labels=expanded_labels, vocab_size=self.config.text_config.vocab_size, **kwargs
            )
        return TagaVLMCausalLMOutputWithPast(
            loss=loss,
            logits=logits,
            cache=outputs.cache,
            hidden_states=outputs.hidden_states,
            attentions=outputs.attentions,
            attention_mask=outputs.attention_mask,
            node_index=outputs.node_index,
            labels=expanded_labels,
        )

    def prepare_inputs_for_generation(
        self,
        input_ids: torch.LongTensor,
        next_sequence_length: int | None = None,
        cache: Cache | None = None,
        attention_mask: torch.LongTensor | None = None,
        inputs_embeds: torch.Tensor | None = None,
        is_first_iteration: bool | None = False,
        **kwargs,
    ) -> dict:
        """Images and distances go to the prefill only; positions always come from the mask."""
        prefill_inputs = {key: kwargs.pop(key, None) for key in GENERATION_PREFILL_ONLY_INPUTS}
        kwargs.pop("position_ids", None)
        model_inputs = super().prepare_inputs_for_generation(
            input_ids,
            next_sequence_length=next_sequence_length,
            cache=cache,
            attention_mask=attention_mask,
            inputs_embeds=inputs_embeds,
            is_first_iteration=is_first_iteration,
            **kwargs,
        )
        model_inputs.pop("position_ids", None)
        if is_first_iteration or not kwargs.get("use_cache", True):
            model_inputs.update({key: value for key, value in prefill_inputs.items() if value is not None})
        return model_inputs

    def _update_model_kwargs_for_generation(self, outputs, model_kwargs, is_encoder_decoder=False, num_new_tokens=1):
        # After an expanding prefill the cache holds L' tokens: continue with the expanded mask.
        expanded_mask = getattr(outputs, "attention_mask", None)
        if expanded_mask is not None and model_kwargs.get("use_cache", True):
            model_kwargs["attention_mask"] = expanded_mask
        model_kwargs.pop("position_ids", None)
        return super()._update_model_kwargs_for_generation(
            outputs, model_kwargs, is_encoder_decoder=is_encoder_decoder, num_new_tokens=num_new_tokens
        )


AutoConfig.register(TagaVLMConfig.model_type, TagaVLMConfig, exist_ok=True)
AutoModel.register(TagaVLMConfig, TagaVLMModel, exist_ok=True)
AutoModelForImageTextToText.register(TagaVLMConfig, TagaVLMForConditionalGeneration, exist_ok=True)

__all__ = [
    "TagaVLMForConditionalGeneration",
    "TagaVLMModel",
    "TagaVLMPreTrainedModel",
    "pool_patch_grid",
    "position_ids_from_mask",
]
