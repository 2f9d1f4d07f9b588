"""Load TagaVLM from the checkpoint layouts researchers actually have, and convert them to ours.

Layouts (detected from ``config.json``):

* ``llava_qwen`` - the authors' TagaVLM release and lmms-lab LLaVA-OneVision base checkpoints
  (LLaVA-NeXT ``LlavaQwenForCausalLM``): Qwen2 keys + ``mm_*`` keys at the top level of
  ``config.json``; tensors ``model.layers.{i}.*``, ``model.mm_projector.{0,2}.*``,
  ``model.image_newline``, ``model.vision_tower.vision_tower.vision_model.*``, ``lm_head.weight`` and,
  for TagaVLM, ``model.layers.{i}.self_attn.sprel_linear.{weight,bias}``. The SigLIP config is not in
  ``config.json`` (it names a hub id), so it is inferred from tensor shapes and that name; nothing is
  downloaded. The image size is NOT ``grid x patch``: SigLIP's patch conv has no padding, so a 384 px
  input gives floor((384 - 14) / 14) + 1 = 27 patches a side, and 27 x 14 = 378 would resize every
  image to the wrong size. It comes from the tower name (``...-patch14-384``) when the name agrees
  with the tensors, else it is the smallest size that gives the stored grid.
  ``sprel_linear`` is applied to +D by the authors, ours to -D: the weight sign is flipped on load.
  A base checkpoint without ``sprel_linear`` starts with STAR at ``star_init`` (zero by default).
* ``hf_llava_onevision`` - transformers' ``LlavaOnevisionForConditionalGeneration`` (``llava-hf/*``).
* ``tagavlm`` - our own ``save_pretrained`` output.

Weights are read from ``model.safetensors`` (optionally sharded with ``model.safetensors.index.json``)
or ``pytorch_model*.bin`` files, which are opened only with ``torch.load(weights_only=True)``.
Missing or mis-shaped tensors raise ``CheckpointError`` listing all of them; unexpected tensors
raise too unless ``allow_unexpected=True`` (then they are listed in a warning). So do integer tensors
where the model holds floats and any NaN / inf value (a corrupted or mis-exported checkpoint would
otherwise evaluate "normally" to garbage), and every unreadable file (not JSON, not safetensors,
a bad config field) is named in the message.
"""
from __future__ import annotations

import enum
import json
import logging
import math
import pickle
import re
import warnings
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch
from huggingface_hub.errors import StrictDataclassError
from transformers import Qwen2Config, SiglipVisionConfig

from .config_utils import check_device, check_output_folder
from .configuration import DEFAULT_IMAGE_TOKEN_ID, DEFAULT_POOL_STRIDE, TagaVLMConfig
from .errors import UserInputError
from .modeling import TagaVLMForConditionalGeneration
from .star_attention import STAR_ATTR

logger = logging.getLogger(__name__)

CONFIG_FILE = "config.json"
SAFETENSORS_FILE = "model.safetensors"
SAFETENSORS_INDEX = "model.safetensors.index.json"
PICKLE_FILE = "pytorch_model.bin"
PICKLE_INDEX = "pytorch_model.bin.index.json"
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json", "tokenizer.model")
"""Any of these next to the weights means the folder ships its tokenizer."""
TOKENIZER_JSON_FILES = ("tokenizer.json", "tokenizer_config.json", "vocab.json", "special_tokens_map.json",
                        "added_tokens.json")
"""Tokenizer files that must parse as JSON (checked first, so the message names the file)."""
FINITE_CHECK_CHUNK = 1 << 24
"""Elements per ``isfinite`` pass: bounds the temporary mask of a 7B embedding to 16 MB."""

LLAVA_QWEN_ARCHITECTURE = "LlavaQwenForCausalLM"
LLAVA_QWEN_MODEL_TYPES = ("llava", "llava_qwen")
"""``model_type`` values LLaVA-NeXT writes for Qwen2 checkpoints (the lmms-lab releases say ``llava``)."""
HF_ONEVISION_MODEL_TYPE = "llava_onevision"

LLAVA_VISION_PREFIX = "model.vision_tower.vision_tower.vision_model."
LLAVA_STAR_SUFFIX = "self_attn.sprel_linear."
OUR_STAR_SUFFIX = f"self_attn.{STAR_ATTR}."

SIGLIP_HEADS_BY_WIDTH = {768: 12, 1024: 16, 1152: 16}
"""Attention heads of the published SigLIP towers by width (base, large, so400m): not inferable from shapes."""
SIGLIP_HEAD_DIM = 64
"""Fallback head size for widths not in ``SIGLIP_HEADS_BY_WIDTH``."""
SIGLIP_LAYER_NORM_EPS = 1e-6
SIGLIP_ACT = "gelu_pytorch_tanh"
KNOWN_FULL_SIGLIP_LAYERS = {(1152, 14, 384): 27}
"""Full encoder depth of published towers keyed by (width, patch, image size): so400m-patch14-384 has 27."""
VISION_TOWER_NAME_SIZES = re.compile(r"patch(\d+)-(\d+)(?:$|[^\d])")
"""``patch{P}-{S}`` in a tower name such as ``google/siglip-so400m-patch14-384``: patch P, image S px."""

QWEN2_CONFIG_KEYS = (
    "vocab_size",
    "hidden_size",
    "intermediate_size",
    "num_hidden_layers",
    "num_attention_heads",
    "num_key_value_heads",
    "hidden_act",
    "max_position_embeddings",
    "initializer_range",
    "rms_norm_eps",
    "tie_word_embeddings",
    "rope_theta",
    "rope_scaling",
    "use_sliding_window",
    "sliding_window",
    "max_window_layers",
    "attention_dropout",
    "bos_token_id",
    "eos_token_id",
)
"""Keys of a LLaVA-NeXT ``config.json`` that describe its Qwen2 language model."""


class CheckpointFormat(str, enum.Enum):
    """On-disk checkpoint layouts ``load_tagavlm`` understands."""

    TAGAVLM = "tagavlm"
    LLAVA_QWEN = "llava_qwen"
    HF_LLAVA_ONEVISION = "hf_llava_onevision"


class CheckpointError(UserInputError, ValueError):
    """A checkpoint folder that cannot be loaded; the message names the files / tensors at fault."""


def _read_json(path: Path, what: str) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError as error:
        raise CheckpointError(f"{path} is not valid JSON ({what}): not UTF-8 text ({error.reason})") from None
    except json.JSONDecodeError as error:
        raise CheckpointError(f"{path} is not valid JSON ({what}): {error}") from None


# --- reading ------------------------------------------------------------------------------------


def read_config_dict(path: str | Path) -> dict[str, Any]:
    """``config.json`` of a checkpoint folder as a dict."""
    config_path = Path(path) / CONFIG_FILE
    if not config_path.is_file():
        raise CheckpointError(f"no {CONFIG_FILE} in {path}")
    config = _read_json(config_path, "the model config")
    if not isinstance(config, dict):
        raise CheckpointError(f"{config_path}: top level must be a JSON object, got {type(config).__name__}")
    for key in ("text_config", "vision_config"):
        if config.get(key) is not None and not isinstance(config[key], dict):
            raise CheckpointError(f"{config_path}: {key} must be a JSON object, got {type(config[key]).__name__}")
    return config


def detect_format(path: str | Path) -> CheckpointFormat:
    """Which layout a folder holds, from its ``config.json``."""
    config = read_config_dict(path)
    model_type = config.get("model_type")
    architectures = config.get("architectures") or []
    if model_type == TagaVLMConfig.model_type:
        return CheckpointFormat.TAGAVLM
    if model_type == HF_ONEVISION_MODEL_TYPE:
        return CheckpointFormat.HF_LLAVA_ONEVISION
    if LLAVA_QWEN_ARCHITECTURE in architectures or (
        model_type in LLAVA_QWEN_MODEL_TYPES and "mm_vision_tower" in config
    ):
        return CheckpointFormat.LLAVA_QWEN
    raise CheckpointError(
        f"{Path(path) / CONFIG_FILE}: unknown checkpoint layout (model_type={model_type!r}, "
        f"architectures={architectures}); expected {TagaVLMConfig.model_type!r}, {HF_ONEVISION_MODEL_TYPE!r} "
        f"or a LLaVA-NeXT {LLAVA_QWEN_ARCHITECTURE} config"
    )


def _weight_files(folder: Path) -> list[Path]:
    for index_name, single_name in ((SAFETENSORS_INDEX, SAFETENSORS_FILE), (PICKLE_INDEX, PICKLE_FILE)):
        index_path = folder / index_name
        if index_path.is_file():
            index = _read_json(index_path, "the shard index")
            weight_map = index.get("weight_map") if isinstance(index, dict) else None
            if not isinstance(weight_map, dict) or not weight_map:
                raise CheckpointError(f"{index_path} has no 'weight_map'")
            odd = sorted({repr(name) for name in weight_map.values()
                          if not isinstance(name, str) or not name or Path(name).name != name})
            if odd:
                raise CheckpointError(f"{index_path}: weight_map names shards that are not file names "
                                      f"in {folder}: {odd[:5]}")
            shards = sorted(set(weight_map.values()))
            absent = [name for name in shards if not (folder / name).is_file()]
            if absent:
                raise CheckpointError(f"{index_path} names shard files that do not exist: {absent}")
            return [folder / name for name in shards]
        if (folder / single_name).is_file():
            return [folder / single_name]
    raise CheckpointError(
        f"no weights in {folder}: expected {SAFETENSORS_FILE}, {SAFETENSORS_INDEX}, {PICKLE_FILE} or {PICKLE_INDEX}"
    )


def _unpickler_reason(error: BaseException) -> str:
    """What torch's weights-only unpickler refused (``unsupported GLOBAL posix.system``), without its
    paragraphs of advice (among them: retry with ``weights_only=False``, which would run the payload)."""
    kept = []
    for line in (line.strip() for line in str(error).splitlines()):
        if not line or line.startswith(("Weights only load failed", "Check the documentation")):
            continue
        if "WeightsUnpickler error:" in line:
            line = line.split("WeightsUnpickler error:", 1)[1].strip()
        if line:
            kept.append(line.rstrip("."))
    return "; ".join(kept) or "an instruction the weights-only unpickler does not allow"


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """All tensors of a checkpoint folder on CPU (safetensors, or pickles with ``weights_only=True``)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    state_dict: dict[str, torch.Tensor] = {}
    for file in _weight_files(Path(path)):
        if file.suffix == ".safetensors":
            try:
                shard = load_file(str(file), device="cpu")
            except (SafetensorError, OSError, ValueError, RuntimeError) as error:
                raise CheckpointError(f"{file} is not a readable safetensors file (corrupt or truncated?): "
                                      f"{error}") from None
        else:
            try:
                with warnings.catch_warnings():  # torch warns (multi-line) about unusual pickle protocols
                    warnings.simplefilter("ignore", UserWarning)
                    shard = torch.load(file, map_location="cpu", weights_only=True)
            except pickle.UnpicklingError as error:  # refused by the weights-only unpickler: never executed
                raise CheckpointError(f"{file}: refused by torch.load(weights_only=True): {_unpickler_reason(error)} "
                                      "(a .bin is a pickle, which can run code when loaded: only plain tensors are "
                                      "accepted, and nothing in it was run); convert it to .safetensors where you "
                                      "trust it (safetensors.torch.save_file) and load that") from None
            except Exception as error:  # noqa: BLE001 - re-raised with the file name
                message = " ".join(str(error).split())
                raise CheckpointError(f"{file} cannot be read with torch.load(weights_only=True): "
                                      f"{message}") from None
            if not isinstance(shard, dict):
                raise CheckpointError(f"{file} does not hold a state dict (got {type(shard).__name__})")
        duplicated = sorted(set(shard) & set(state_dict))
        if duplicated:
            raise CheckpointError(f"{file} repeats tensors of an earlier shard: {duplicated[:10]}")
        state_dict.update(shard)
    return state_dict


def load_tokenizer(path: str | Path) -> Any | None:
    """The tokenizer stored next to the weights (local files only), or None when there is none."""
    folder = Path(path)
    if not any((folder / name).is_file() for name in TOKENIZER_FILES):
        return None
    for name in TOKENIZER_JSON_FILES:
        if (folder / name).is_file():
            _read_json(folder / name, "a tokenizer file")
    from transformers import AutoTokenizer, PreTrainedConfig

    # A bare config keeps AutoTokenizer from parsing a foreign config.json (LLaVA-NeXT's says
    # model_type "llava", which transformers reads as an unrelated LlavaConfig); the tokenizer class
    # comes from tokenizer_config.json.
    try:
        return AutoTokenizer.from_pretrained(str(folder), local_files_only=True, config=PreTrainedConfig())
    except Exception as error:  # noqa: BLE001 - any failure here is a bad tokenizer file; named below
        message = f"{type(error).__name__}: {' '.join(str(error).split())}"
        raise CheckpointError(f"the tokenizer files in {folder} cannot be loaded: {message}") from None


# --- llava_qwen (authors' TagaVLM, LLaVA-OneVision base) ----------------------------------------


def _count_layers(keys: Iterable[str], prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"(\d+)\.")
    indices = {int(match.group(1)) for key in keys if (match := pattern.match(key))}
    if indices and indices != set(range(max(indices) + 1)):
        raise CheckpointError(f"layers under {prefix!r} are not contiguous: found {sorted(indices)}")
    return len(indices)


def _require(state_dict: dict[str, torch.Tensor], keys: Iterable[str], where: str) -> None:
    absent = [key for key in keys if key not in state_dict]
    if absent:
        raise CheckpointError(f"{where}: missing tensors needed to infer the model shape: {absent}")


def patches_per_side(image_size: int, patch_size: int) -> int:
    """Patches along one side of a SigLIP input: the stride-``patch`` conv without padding."""
    return (image_size - patch_size) // patch_size + 1


def infer_image_size(side: int, patch_size: int, tower_name: str | None = None) -> int:
    """The SigLIP input size of a tower with ``side`` x ``side`` patches of ``patch_size`` px.

    The tower name's ``patch{P}-{S}`` wins when P is the stored patch size and S gives the stored
    grid (so400m-patch14-384: 27 patches a side at 384 px); otherwise ``side * patch_size``, the
    only size at which the grid covers the image exactly (never the name of another tower).
    """
    match = VISION_TOWER_NAME_SIZES.search(tower_name or "")
    if match is not None:
        named_patch, named_size = int(match.group(1)), int(match.group(2))
        if named_patch == patch_size and patches_per_side(named_size, patch_size) == side:
            return named_size
        logger.warning("vision tower %r does not match the stored %dx%d grid of %d px patches; image size %d",
                       tower_name, side, side, patch_size, side * patch_size)
    return side * patch_size


def infer_siglip_config(
    state_dict: dict[str, torch.Tensor],
    prefix: str,
    full_layers: int | None = None,
    vision_overrides: dict[str, Any] | None = None,
    tower_name: str | None = None,
) -> tuple[SiglipVisionConfig, int]:
    """SigLIP config from the tensors under ``prefix`` (and ``tower_name``, the checkpoint's
    ``mm_vision_tower``, for the image size: :func:`infer_image_size`); returns (config, layers present).

    ``full_layers`` is the depth of the published tower; by default the known so400m depth, else
    one more than stored (LLaVA-NeXT deletes the last layer before saving). The head count cannot
    be read from shapes: it comes from ``SIGLIP_HEADS_BY_WIDTH`` unless ``vision_overrides`` sets
    ``num_attention_heads`` (or any other ``SiglipVisionConfig`` field).
    """
    patch_key = f"{prefix}embeddings.patch_embedding.weight"
    position_key = f"{prefix}embeddings.position_embedding.weight"
    fc1_key = f"{prefix}encoder.layers.0.mlp.fc1.weight"
    _require(state_dict, [patch_key, position_key, fc1_key], "SigLIP vision tower")
    hidden_size, num_channels, patch_size, _ = state_dict[patch_key].shape
    num_positions = state_dict[position_key].shape[0]
    side = math.isqrt(num_positions)
    if side * side != num_positions:
        raise CheckpointError(f"{position_key} has {num_positions} positions, not a square patch grid")
    image_size = infer_image_size(side, patch_size, tower_name)
    stored_layers = _count_layers(state_dict, f"{prefix}encoder.layers.")
    if full_layers is None:
        full_layers = KNOWN_FULL_SIGLIP_LAYERS.get((hidden_size, patch_size, image_size), stored_layers + 1)
    heads = SIGLIP_HEADS_BY_WIDTH.get(hidden_size, max(1, hidden_size // SIGLIP_HEAD_DIM))
    config = SiglipVisionConfig(
        hidden_size=hidden_size,
        intermediate_size=state_dict[fc1_key].shape[0],
        num_hidden_layers=full_layers,
        num_attention_heads=heads,
        num_channels=num_channels,
        image_size=image_size,
        patch_size=patch_size,
        hidden_act=SIGLIP_ACT,
        layer_norm_eps=SIGLIP_LAYER_NORM_EPS,
        vision_use_head=False,
    )
    for key, value in (vision_overrides or {}).items():
        if not hasattr(config, key):
            raise CheckpointError(f"vision override {key!r} is not a SiglipVisionConfig field")
        setattr(config, key, value)
    if config.hidden_size % config.num_attention_heads:
        raise CheckpointError(
            f"SigLIP width {config.hidden_size} is not divisible by num_attention_heads={config.num_attention_heads}"
        )
    return config, stored_layers


def config_from_llava_qwen(
    config_dict: dict[str, Any],
    state_dict: dict[str, torch.Tensor],
    full_vision_layers: int | None = None,
    vision_overrides: dict[str, Any] | None = None,
    **overrides: Any,
) -> TagaVLMConfig:
    """``TagaVLMConfig`` of a LLaVA-NeXT ``llava_qwen`` checkpoint (config keys + tensor shapes)."""
    text_fields = {
        key: config_dict[key] for key in QWEN2_CONFIG_KEYS if key in config_dict and config_dict[key] is not None
    }
    embed_key = "model.embed_tokens.weight"
    _require(state_dict, [embed_key], "Qwen2 language model")
    text_fields["vocab_size"] = state_dict[embed_key].shape[0]
    text_fields.setdefault("tie_word_embeddings", "lm_head.weight" not in state_dict)
    text_config = Qwen2Config(**text_fields)
    vision_config, _ = infer_siglip_config(
        state_dict, LLAVA_VISION_PREFIX, full_vision_layers, vision_overrides, config_dict.get("mm_vision_tower")
    )
    projector_type = config_dict.get("mm_projector_type", "mlp2x_gelu")
    select_feature = config_dict.get("mm_vision_select_feature", "patch")
    if select_feature != "patch":
        raise CheckpointError(
            f"mm_vision_select_feature={select_feature!r}: only 'patch' (SigLIP, no CLS) is supported"
        )
    fields: dict[str, Any] = {
        "projector_type": projector_type,
        "vision_feature_layer": int(config_dict.get("mm_vision_select_layer", -2)),
        "pool_stride": int(config_dict.get("mm_spatial_pool_stride") or DEFAULT_POOL_STRIDE),
        "pool_mode": config_dict.get("mm_spatial_pool_mode", "bilinear"),
        "use_image_newline": "model.image_newline" in state_dict,
        "image_token_id": int(config_dict.get("image_token_index", DEFAULT_IMAGE_TOKEN_ID)),
        "tie_word_embeddings": bool(text_config.tie_word_embeddings),
    }
    fields.update(overrides)
    return TagaVLMConfig(vision_config=vision_config, text_config=text_config, **fields)


def map_llava_qwen_state_dict(
    state_dict: dict[str, torch.Tensor], config: TagaVLMConfig
) -> tuple[dict[str, torch.Tensor], list[str], list[str]]:
    """Rename ``llava_qwen`` tensors to ours; returns (mapped, dropped-on-purpose, unknown keys).

    ``sprel_linear.weight`` is negated (authors: ``w * D``; ours: ``w * (-D)``); its bias is kept.
    SigLIP layers past ``vision_feature_layer`` and its post-layernorm / head are dropped: LLaVA-NeXT
    never uses them.
    """
    kept_layers = config.num_vision_layers_kept
    mapped: dict[str, torch.Tensor] = {}
    dropped: list[str] = []
    unknown: list[str] = []
    vision_layer = re.compile(r"encoder\.layers\.(\d+)\.")
    for key, tensor in state_dict.items():
        if key.startswith(LLAVA_VISION_PREFIX):
            rest = key[len(LLAVA_VISION_PREFIX):]
            match = vision_layer.match(rest)
            if rest.startswith(("post_layernorm.", "head.")) or (match and int(match.group(1)) >= kept_layers):
                dropped.append(key)
            else:
                mapped[f"model.vision_tower.{rest}"] = tensor
        elif key.startswith("model.mm_projector."):
            index_to_name = {"0": "linear_1", "2": "linear_2"}
            parts = key[len("model.mm_projector."):].split(".", 1)
            if parts[0] in index_to_name and len(parts) == 2:
                mapped[f"model.multi_modal_projector.{index_to_name[parts[0]]}.{parts[1]}"] = tensor
            else:
                unknown.append(key)
        elif key == "model.image_newline":
            mapped["model.image_newline"] = tensor
        elif key == "lm_head.weight":
            mapped["lm_head.weight"] = tensor
        elif key.startswith("model.") and LLAVA_STAR_SUFFIX in key:
            name = key[len("model."):].replace(LLAVA_STAR_SUFFIX, OUR_STAR_SUFFIX)
            value = -tensor if key.endswith(".weight") else tensor
            mapped[f"model.language_model.{name}"] = value
        elif key.startswith(("model.layers.", "model.embed_tokens.", "model.norm.")):
            mapped[f"model.language_model.{key[len('model.'):]}"] = tensor
        else:
            unknown.append(key)
    return mapped, dropped, unknown


# --- transformers-native LLaVA-OneVision --------------------------------------------------------


HF_ONEVISION_RENAMES = (
    ("language_model.model.", "model.language_model."),
    ("language_model.lm_head.", "lm_head."),
    ("model.vision_tower.vision_model.", "model.vision_tower."),
    ("vision_tower.vision_model.", "model.vision_tower."),
    ("model.vision_tower.", "model.vision_tower."),
    ("vision_tower.", "model.vision_tower."),
    ("model.multi_modal_projector.", "model.multi_modal_projector."),
    ("multi_modal_projector.", "model.multi_modal_projector."),
    ("model.language_model.", "model.language_model."),
    ("model.image_newline", "model.image_newline"),
    ("image_newline", "model.image_newline"),
    ("lm_head.", "lm_head."),
)
"""(on-disk prefix, our prefix), first match wins: transformers 5 writes the legacy names
(``language_model.model.*``) and reads both; older releases nest SigLIP under ``vision_model``."""


def config_from_hf_onevision(config_dict: dict[str, Any], **overrides: Any) -> TagaVLMConfig:
    """``TagaVLMConfig`` of a transformers ``LlavaOnevisionForConditionalGeneration`` checkpoint."""
    strategy = config_dict.get("vision_feature_select_strategy", "full")
    if strategy != "full":
        raise CheckpointError(
            f"vision_feature_select_strategy={strategy!r}: only 'full' (SigLIP has no CLS) is supported"
        )
    layer = config_dict.get("vision_feature_layer", -1)
    if not isinstance(layer, int):
        raise CheckpointError(
            f"vision_feature_layer={layer!r}: a single layer is required (multi-layer features are not)"
        )
    text_dict = dict(config_dict.get("text_config") or {})
    vision_dict = dict(config_dict.get("vision_config") or {})
    if not text_dict or not vision_dict:
        raise CheckpointError("LLaVA-OneVision config.json lacks 'text_config' or 'vision_config'")
    text_dict.pop("model_type", None)
    vision_dict.pop("model_type", None)
    text_config = Qwen2Config(**text_dict)
    fields: dict[str, Any] = {
        "vision_feature_layer": layer,
        "image_token_id": int(config_dict.get("image_token_index", DEFAULT_IMAGE_TOKEN_ID)),
        "tie_word_embeddings": bool(config_dict.get("tie_word_embeddings") or text_config.tie_word_embeddings),
    }
    fields.update(overrides)
    return TagaVLMConfig(vision_config=SiglipVisionConfig(**vision_dict), text_config=text_config, **fields)


def map_hf_onevision_state_dict(
    state_dict: dict[str, torch.Tensor], config: TagaVLMConfig
) -> tuple[dict[str, torch.Tensor], list[str], list[str]]:
    """Rename HF LLaVA-OneVision tensors to ours; returns (mapped, dropped-on-purpose, unknown keys)."""
    kept_layers = config.num_vision_layers_kept
    vision_layer = re.compile(r"model\.vision_tower\.encoder\.layers\.(\d+)\.")
    mapped: dict[str, torch.Tensor] = {}
    dropped: list[str] = []
    unknown: list[str] = []
    for key, tensor in state_dict.items():
        name = next((new + key[len(old):] for old, new in HF_ONEVISION_RENAMES if key.startswith(old)), None)
        if name is None:
            unknown.append(key)
            continue
        match = vision_layer.match(name)
        if name.startswith(("model.vision_tower.post_layernorm.", "model.vision_tower.head.")) or (
            match and int(match.group(1)) >= kept_layers
        ):
            dropped.append(key)
            continue
        mapped[name] = tensor
    return mapped, dropped, unknown


# --- loading ------------------------------------------------------------------------------------


def load_mapped_state_dict(
    model: TagaVLMForConditionalGeneration,
    mapped: dict[str, torch.Tensor],
    unknown: list[str],
    source: str,
    allow_missing_star: bool,
    allow_unexpected: bool = False,
    progress: bool = False,
) -> None:
    """Copy ``mapped`` into ``model`` after checking every tensor; errors list all problems at once.

    ``progress``: a progress bar over the tensors while their values are checked (on stderr, and only
    when it is a terminal).
    """
    expected = model.state_dict()
    tied = _tied_keys(model)
    star_keys = {key for key in expected if OUR_STAR_SUFFIX in key}
    missing = sorted(key for key in expected if key not in mapped and key not in tied)
    missing_star = [key for key in missing if key in star_keys]
    unexpected = sorted(unknown + [key for key in mapped if key not in expected])
    shape_problems, unexpected_problems = _structure_problems(expected, mapped, unknown, tied, allow_missing_star,
                                                              allow_unexpected)
    problems = list(shape_problems)
    not_float = sorted(
        f"{key}: {str(tensor.dtype).removeprefix('torch.')}"
        for key, tensor in mapped.items()
        if key in expected and expected[key].is_floating_point() and not tensor.is_floating_point()
    )
    non_finite = _non_finite_tensors({key: tensor for key, tensor in mapped.items() if key in expected}, progress)
    if not_float:
        problems.append(f"non-float tensors where the model holds floats ({len(not_float)}): {not_float}")
    if non_finite:
        problems.append(f"tensors with NaN or inf values ({len(non_finite)}): {non_finite}")
    problems += unexpected_problems
    if problems:
        raise CheckpointError(f"{source}: " + "; ".join(problems))
    if unexpected:
        logger.warning("%s: ignoring %d unexpected tensors: %s", source, len(unexpected), unexpected)
    if missing_star:
        logger.warning(
            "%s has no STAR tensors; STAR starts at init=%r (zero = the base model exactly) in %d layers",
            source,
            model.config.star_init,
            len(missing_star) // 2,
        )
    loadable = {key: tensor for key, tensor in mapped.items() if key in expected}
    model.load_state_dict(loadable, strict=False)
    model.tie_weights()


def _tied_keys(model: torch.nn.Module) -> set[str]:
    return set(getattr(model, "all_tied_weights_keys", {}) or {}) if model.config.tie_word_embeddings else set()


def _structure_problems(expected: dict[str, torch.Tensor], mapped: dict[str, torch.Tensor], unknown: list[str],
                        tied: set[str], allow_missing_star: bool,
                        allow_unexpected: bool) -> tuple[list[str], list[str]]:
    """(missing and mis-shaped, unexpected) tensor problems: what names and shapes alone tell
    (``expected`` may be meta tensors)."""
    star_keys = {key for key in expected if OUR_STAR_SUFFIX in key}
    missing = sorted(key for key in expected if key not in mapped and key not in tied)
    missing_star = [key for key in missing if key in star_keys]
    missing_other = [key for key in missing if key not in star_keys]
    mis_shaped = sorted(
        f"{key}: checkpoint {tuple(tensor.shape)} vs model {tuple(expected[key].shape)}"
        for key, tensor in mapped.items()
        if key in expected and tuple(tensor.shape) != tuple(expected[key].shape)
    )
    unexpected = sorted(unknown + [key for key in mapped if key not in expected])
    problems = []
    if missing_other or (missing_star and not allow_missing_star):
        problems.append(f"missing tensors ({len(missing_other) + len(missing_star)}): {missing_other + missing_star}")
    if mis_shaped:
        problems.append(f"mis-shaped tensors ({len(mis_shaped)}): {mis_shaped}")
    extra = [f"unexpected tensors ({len(unexpected)}): {unexpected}"] if unexpected and not allow_unexpected else []
    return problems, extra


def _check_shapes_before_building(config: TagaVLMConfig, dtype: torch.dtype, mapped: dict[str, torch.Tensor],
                                  unknown: list[str], source: str, allow_missing_star: bool,
                                  allow_unexpected: bool) -> None:
    """Compare the stored tensors with the model ``config`` describes *before* allocating it: the model
    is built on the meta device (shapes, no memory), so a config with absurd sizes (``hidden_size``
    1e9 on a 0.6 MB checkpoint) is refused at once instead of allocating gigabytes first."""
    try:
        with torch.device("meta"):
            skeleton = TagaVLMForConditionalGeneration._from_config(config, dtype=dtype)
    except (ValueError, TypeError, RuntimeError, NotImplementedError):
        return  # the real build below reports what is wrong with the config
    shape_problems, unexpected_problems = _structure_problems(skeleton.state_dict(), mapped, unknown,
                                                              _tied_keys(skeleton), allow_missing_star,
                                                              allow_unexpected)
    if shape_problems or unexpected_problems:
        raise CheckpointError(f"{source}: " + "; ".join(shape_problems + unexpected_problems))


def _non_finite_tensors(tensors: dict[str, torch.Tensor], progress: bool = False) -> list[str]:
    """Names (with counts) of the floating-point tensors holding a NaN or an infinity."""
    from tqdm.auto import tqdm

    found = []
    for key, tensor in tqdm(tensors.items(), desc="checking tensors", unit="tensor", total=len(tensors),
                            disable=None if progress else True):  # None: shown only on a terminal
        if not tensor.is_floating_point():
            continue
        bad = sum(int((~torch.isfinite(chunk)).sum()) for chunk in tensor.reshape(-1).split(FINITE_CHECK_CHUNK))
        if bad:
            found.append(f"{key} ({bad} of {tensor.numel()} values)")
    return sorted(found)


def _build_config(layout: CheckpointFormat, folder: Path, config_dict: dict[str, Any],
                  state_dict: dict[str, torch.Tensor], full_vision_layers: int | None,
                  vision_overrides: dict[str, Any] | None, config_overrides: dict[str, Any]) -> TagaVLMConfig:
    """The model config of a checkpoint; a field of the wrong type or value names ``config.json``."""
    try:
        if layout is CheckpointFormat.TAGAVLM:
            return TagaVLMConfig.from_pretrained(str(folder), **config_overrides)
        if layout is CheckpointFormat.LLAVA_QWEN:
            return config_from_llava_qwen(config_dict, state_dict, full_vision_layers, vision_overrides,
                                          **config_overrides)
        return config_from_hf_onevision(config_dict, **config_overrides)
    except CheckpointError:
        raise
    except (StrictDataclassError, TypeError, ValueError) as error:
        message = " ".join(str(error).split())
        raise CheckpointError(f"{folder / CONFIG_FILE}: bad model config: {message}") from None


def load_tagavlm(
    path: str | Path,
    torch_dtype: torch.dtype | None = None,
    device: str | torch.device | None = None,
    star_init: str | None = None,
    full_vision_layers: int | None = None,
    vision_overrides: dict[str, Any] | None = None,
    allow_unexpected: bool = False,
    progress: bool = False,
    **config_overrides: Any,
) -> tuple[TagaVLMForConditionalGeneration, Any | None]:
    """Load any supported layout as ``TagaVLMForConditionalGeneration``; returns (model in eval mode,
    tokenizer or None).

    torch_dtype: dtype to build the model in; default the dtype the weights were stored in.
    device: where to put the model (CPU by default).
    star_init: init of STAR weights a checkpoint lacks (``zero``/``normal``); default the config's.
    full_vision_layers: depth of the published SigLIP tower for ``llava_qwen`` checkpoints when it is
        not the known so400m one (the default assumes LLaVA-NeXT stored all but the last layer).
    vision_overrides: ``SiglipVisionConfig`` fields for ``llava_qwen`` checkpoints whose tower is not
        a published SigLIP width (e.g. ``{"num_attention_heads": 4}``); shapes give the rest.
    config_overrides: ``TagaVLMConfig`` fields to set (e.g. ``pool_stride=3``, ``star_enabled=False``).
    progress: a progress bar over the tensors while they are checked (stderr, only on a terminal).
    """
    if device is not None:
        check_device(str(device))
    folder = Path(path)
    layout = detect_format(folder)
    if star_init is not None:
        config_overrides["star_init"] = star_init
    config_dict = read_config_dict(folder)
    state_dict = read_state_dict(folder)
    config = _build_config(layout, folder, config_dict, state_dict, full_vision_layers, vision_overrides,
                           config_overrides)
    if layout is CheckpointFormat.TAGAVLM:
        mapped, dropped, unknown = state_dict, [], []
    elif layout is CheckpointFormat.LLAVA_QWEN:
        logger.info("%s: inferred SigLIP config %s", folder, config.vision_config.to_diff_dict())
        mapped, dropped, unknown = map_llava_qwen_state_dict(state_dict, config)
    else:
        mapped, dropped, unknown = map_hf_onevision_state_dict(state_dict, config)
    if dropped:
        logger.info("%s: not loading %d tensors the model never uses: %s", folder, len(dropped), dropped)
    dtype = torch_dtype if torch_dtype is not None else stored_dtype(mapped)
    source = f"{layout.value} checkpoint {folder}"
    _check_shapes_before_building(config, dtype, mapped, unknown, source,
                                  allow_missing_star=layout is not CheckpointFormat.TAGAVLM,
                                  allow_unexpected=allow_unexpected)
    try:
        model = TagaVLMForConditionalGeneration._from_config(config, dtype=dtype)
    except (ValueError, TypeError, RuntimeError) as error:
        message = " ".join(str(error).split())
        raise CheckpointError(f"{folder / CONFIG_FILE}: the config describes a model that cannot be built: "
                              f"{message}") from None
    load_mapped_state_dict(
        model,
        mapped,
        unknown,
        source,
        allow_missing_star=layout is not CheckpointFormat.TAGAVLM,
        allow_unexpected=allow_unexpected,
        progress=progress,
    )
    if device is not None:
        model = model.to(device=device)
    return model.eval(), load_tokenizer(folder)


def stored_dtype(state_dict: dict[str, torch.Tensor]) -> torch.dtype:
    """The dtype the language model was saved in (the model is built in it unless told otherwise)."""
    embed = state_dict.get("model.language_model.embed_tokens.weight")
    return embed.dtype if embed is not None and embed.is_floating_point() else torch.float32


def convert_checkpoint(
    src: str | Path, dst: str | Path, max_shard_size: str = "5GB", **load_kwargs: Any
) -> CheckpointFormat:
    """Write ``src`` (any supported layout) to ``dst`` in our format (+ its tokenizer); returns the
    source layout. ``dst`` must be a new or empty folder: writing into a used one would mix old and
    new shards under one index. It is checked before the (possibly long) load."""
    source, target = Path(src), Path(dst)
    if (target / CONFIG_FILE).exists():
        raise CheckpointError(f"{target} already holds a checkpoint ({CONFIG_FILE}); choose an empty folder")
    check_output_folder(target, "destination", require_empty=True)
    layout = detect_format(source)
    model, tokenizer = load_tagavlm(source, **load_kwargs)
    target.mkdir(parents=True, exist_ok=True)
    model.save_pretrained(str(target), max_shard_size=max_shard_size)
    if tokenizer is not None:
        tokenizer.save_pretrained(str(target))
    logger.info("converted %s checkpoint %s -> %s", layout.value, source, target)
    return layout


__all__ = [
    "CheckpointError",
    "CheckpointFormat",
    "convert_checkpoint",
    "detect_format",
    "load_tagavlm",
    "read_state_dict",
]
