"""``TagaVLMConfig``: a LLaVA-OneVision style VLM (SigLIP + 2-layer MLP + Qwen2) with STAR-Att.

The config is a transformers ``PreTrainedConfig`` (a dataclass in transformers 5), so it saves to and
loads from ``config.json`` with ``save_pretrained`` / ``from_pretrained`` and is registered with
``AutoConfig`` under ``model_type="tagavlm"``.

``vision_config`` describes the *full* SigLIP tower as published (e.g. 27 layers for
``so400m-patch14-384``); ``vision_feature_layer`` says which hidden state feeds the projector, in the
``hidden_states`` indexing of transformers (index 0 = patch embeddings, so ``-2`` = the output of
the second-to-last encoder layer). The model only builds the layers it needs.
"""
from __future__ import annotations

import math
from typing import Any

from huggingface_hub.dataclasses import strict
from transformers import AutoConfig
from transformers.configuration_utils import PreTrainedConfig, SubConfigSpec

PROJECTOR_TYPES = ("mlp2x_gelu",)
"""Supported projector layouts (LLaVA naming). ``mlp2x_gelu`` = Linear(Dv, H), GELU, Linear(H, H)."""
POOL_MODES = ("bilinear", "average", "max")
"""2-D pooling of the projected patch grid, as LLaVA-NeXT ``get_2dPool``."""
STAR_INITS = ("zero", "normal")
"""STAR weight initialisations: ``zero`` (model == base VLM) or ``normal`` (authors' N(0, std))."""
STAR_ATTN_IMPLEMENTATIONS = ("star_sdpa", "star_flex", "star_eager")
"""Registered STAR-Att kernels: the folded-bias SDPA path, the FlexAttention path (``star_flex.py``; falls
back to ``star_sdpa`` where FlexAttention cannot run) and the materialised-bias reference."""
PLAIN_ATTN_IMPLEMENTATION = "sdpa"
"""Attention used when STAR is disabled (the no-STAR ablation)."""

DEFAULT_IMAGE_TOKEN_ID = 151646
"""``<image>`` placeholder id of the LLaVA-OneVision Qwen2 tokenizer (first id after the Qwen2 specials)."""
DEFAULT_POOL_STRIDE = 3
"""27x27 SigLIP grid -> 9x9 (81 tokens) + 1 newline = the 82 tokens per node of the released model."""
DEFAULT_STAR_STD = 0.02
"""Std of the authors' normal STAR initialisation."""


@strict
class TagaVLMConfig(PreTrainedConfig):
    r"""
    vision_config (`SiglipVisionConfig` or `dict`): the full SigLIP vision tower.
    text_config (`Qwen2Config` or `dict`): the Qwen2 language model.
    projector_type (`str`, defaults to `"mlp2x_gelu"`): projector layout.
    vision_feature_layer (`int`, defaults to `-2`): SigLIP hidden state fed to the projector
        (transformers ``hidden_states`` indexing); no post-layernorm is applied, as in LLaVA-NeXT.
    pool_stride (`int`, defaults to 3): 2-D pooling stride on the projected patch grid
        (output side = ceil(grid / stride)); 1 disables pooling.
    pool_mode (`str`, defaults to `"bilinear"`): ``bilinear`` (interpolate), ``average`` or ``max``.
    use_image_newline (`bool`, defaults to True): append the learned ``image_newline`` token.
    image_token_id (`int`): id of the single ``<image>`` placeholder per node image in ``input_ids``.
    star_enabled (`bool`, defaults to True): False = the no-STAR ablation (plain SDPA, no parameters).
    star_init (`str`, defaults to `"zero"`): STAR weight init, ``zero`` or ``normal``.
    star_std (`float`, defaults to 0.02): std of the ``normal`` init.
    star_attn_implementation (`str`, defaults to `"star_sdpa"`): ``star_sdpa`` (fast), ``star_flex``
        (FlexAttention) or ``star_eager`` (reference).
    vision_trainable (`bool`, defaults to False): train the SigLIP tower (frozen in the paper).
    """

    model_type = "tagavlm"
    sub_configs_defaults = {
        "vision_config": SubConfigSpec(config_class=AutoConfig, model_type="siglip_vision_model"),
        "text_config": SubConfigSpec(config_class=AutoConfig, model_type="qwen2"),
    }

    vision_config: dict | PreTrainedConfig | None = None
    text_config: dict | PreTrainedConfig | None = None
    projector_type: str = "mlp2x_gelu"
    vision_feature_layer: int = -2
    pool_stride: int = DEFAULT_POOL_STRIDE
    pool_mode: str = "bilinear"
    use_image_newline: bool = True
    image_token_id: int = DEFAULT_IMAGE_TOKEN_ID
    star_enabled: bool = True
    star_init: str = "zero"
    star_std: float = DEFAULT_STAR_STD
    star_attn_implementation: str = "star_sdpa"
    vision_trainable: bool = False
    tie_word_embeddings: bool = False

    def __post_init__(self, **kwargs: Any) -> None:
        super().__post_init__(**kwargs)
        if not self.tie_word_embeddings and getattr(self.text_config, "tie_word_embeddings", False):
            self.tie_word_embeddings = True
        self._validate_tagavlm_fields()

    def _validate_tagavlm_fields(self) -> None:
        """Fail at construction with the offending field named, not deep inside a forward pass."""
        if self.projector_type not in PROJECTOR_TYPES:
            raise ValueError(f"TagaVLMConfig.projector_type={self.projector_type!r}; expected one of {PROJECTOR_TYPES}")
        if self.pool_mode not in POOL_MODES:
            raise ValueError(f"TagaVLMConfig.pool_mode={self.pool_mode!r}; expected one of {POOL_MODES}")
        if not isinstance(self.pool_stride, int) or self.pool_stride < 1:
            raise ValueError(f"TagaVLMConfig.pool_stride={self.pool_stride!r}; expected an int >= 1")
        if self.star_init not in STAR_INITS:
            raise ValueError(f"TagaVLMConfig.star_init={self.star_init!r}; expected one of {STAR_INITS}")
        if not self.star_std >= 0.0:
            raise ValueError(f"TagaVLMConfig.star_std={self.star_std!r}; expected >= 0")
        if self.star_attn_implementation not in STAR_ATTN_IMPLEMENTATIONS:
            raise ValueError(
                f"TagaVLMConfig.star_attn_implementation={self.star_attn_implementation!r}; "
                f"expected one of {STAR_ATTN_IMPLEMENTATIONS}"
            )
        num_layers = self.vision_config.num_hidden_layers
        if not -(num_layers + 1) <= self.vision_feature_layer <= num_layers or self.vision_feature_layer == 0:
            raise ValueError(
                f"TagaVLMConfig.vision_feature_layer={self.vision_feature_layer} is outside the SigLIP tower "
                f"(vision_config.num_hidden_layers={num_layers}; 0 = patch embeddings is not supported)"
            )
        vocab_size = self.text_config.vocab_size
        if not 0 <= self.image_token_id < vocab_size:
            raise ValueError(
                f"TagaVLMConfig.image_token_id={self.image_token_id} is outside the vocabulary "
                f"(text_config.vocab_size={vocab_size})"
            )

    @property
    def num_vision_layers_kept(self) -> int:
        """SigLIP encoder layers actually built: those up to ``vision_feature_layer``."""
        total = self.vision_config.num_hidden_layers
        layer = self.vision_feature_layer
        return total + 1 + layer if layer < 0 else layer

    @property
    def patch_grid(self) -> int:
        """Side of the SigLIP patch grid (27 for 384 / 14)."""
        return self.vision_config.image_size // self.vision_config.patch_size

    @property
    def pooled_grid(self) -> int:
        """Side of the pooled grid as LLaVA-NeXT ``get_2dPool``: ``ceil(grid / stride)`` for bilinear,
        ``floor`` for the non-overlapping average / max windows."""
        if self.pool_mode == "bilinear":
            return math.ceil(self.patch_grid / self.pool_stride)
        return self.patch_grid // self.pool_stride

    @property
    def tokens_per_image(self) -> int:
        """Visual tokens that replace one ``<image>`` placeholder (82 by default)."""
        return self.pooled_grid**2 + int(self.use_image_newline)

    @property
    def unpooled_tokens_per_image(self) -> int:
        """Visual tokens of an image encoded without pooling (730 for the released model): what the
        authors' code feeds when a prompt holds a single image."""
        return self.patch_grid**2 + int(self.use_image_newline)

    @property
    def attention_implementation(self) -> str:
        """The attention the language model runs with (STAR kernel, or plain SDPA without STAR)."""
        return self.star_attn_implementation if self.star_enabled else PLAIN_ATTN_IMPLEMENTATION


__all__ = ["TagaVLMConfig"]
