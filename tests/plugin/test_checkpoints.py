"""Checkpoint interop: each layout is WRITTEN here in its exact on-disk form (config keys and tensor
names, independently of the loader's renaming code) and must load to the writer's logits."""
from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import pytest
import torch
from safetensors.torch import save_file
from transformers import LlavaOnevisionConfig, LlavaOnevisionForConditionalGeneration

from harness_adapters.cli import SUBCOMMANDS
from harness_adapters.cli.convert import add_convert_command
from tagavlm_plugin.checkpoints import (
    CheckpointError,
    CheckpointFormat,
    convert_checkpoint,
    detect_format,
    load_tagavlm,
)
from tagavlm_plugin.config_utils import ConfigError
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration, position_ids_from_mask
from tagavlm_plugin.presets import TINY_IMAGE_TOKEN_ID, tiny_config, tiny_tokenizer

IMG = TINY_IMAGE_TOKEN_ID
PAD_ID = 0
EXACT = 1e-6
SIGLIP_ID = "google/siglip-so400m-patch14-384"
TINY_VISION_HEADS = {"num_attention_heads": 4}
"""The tiny tower is not a published SigLIP width, so its head count is given (shapes cannot tell)."""
LLAVA_VISION = "model.vision_tower.vision_tower.vision_model."


def build(seed: int = 0, star_std: float | None = 0.5, **overrides) -> TagaVLMForConditionalGeneration:
    torch.manual_seed(seed)
    model = TagaVLMForConditionalGeneration(tiny_config(**overrides)).eval()
    if star_std:
        with torch.no_grad():
            for layer in model.language_model.layers:
                layer.self_attn.star_proj.weight.normal_(0.0, star_std)
                layer.self_attn.star_proj.bias.normal_(0.0, star_std)
    return model


def batch() -> dict[str, torch.Tensor]:
    input_ids = torch.tensor([[PAD_ID, 5, IMG, 6, IMG, 7], [8, IMG, 9, IMG, 10, IMG]])
    generator = torch.Generator().manual_seed(11)
    distances = torch.zeros(2, 3, 3)
    distances[0, :2, :2] = torch.tensor([[0.0, 3.0], [3.0, 0.0]])
    distances[1] = torch.tensor([[0.0, 2.0, 5.0], [2.0, 0.0, 3.5], [5.0, 3.5, 0.0]])
    return {
        "input_ids": input_ids,
        "attention_mask": (input_ids != PAD_ID).long(),
        "pixel_values": torch.randn(5, 3, 56, 56, generator=generator),
        "node_distances": distances,
    }


def logits(model) -> torch.Tensor:
    with torch.no_grad():
        return model(**batch()).logits


# --- writers of the foreign layouts -------------------------------------------------------------


def llava_qwen_config(model: TagaVLMForConditionalGeneration, with_star: bool) -> dict:
    """config.json as LLaVA-NeXT writes it for LlavaQwenForCausalLM (Qwen2 keys at top level)."""
    text = model.config.text_config
    config = {
        "architectures": ["LlavaQwenForCausalLM"],
        "model_type": "llava",
        "hidden_size": text.hidden_size,
        "intermediate_size": text.intermediate_size,
        "num_hidden_layers": text.num_hidden_layers,
        "num_attention_heads": text.num_attention_heads,
        "num_key_value_heads": text.num_key_value_heads,
        "hidden_act": "silu",
        "max_position_embeddings": text.max_position_embeddings,
        "rms_norm_eps": text.rms_norm_eps,
        "rope_theta": text.rope_parameters["rope_theta"],
        "rope_scaling": None,
        "sliding_window": 1024,
        "use_sliding_window": False,
        "max_window_layers": 2,
        "vocab_size": text.vocab_size,
        "tie_word_embeddings": False,
        "torch_dtype": "float32",
        "use_cache": True,
        "image_token_index": IMG,
        "image_aspect_ratio": "pad",
        "image_grid_pinpoints": [[384, 384], [384, 768]],
        "image_crop_resolution": None,
        "image_split_resolution": None,
        "mm_hidden_size": model.config.vision_config.hidden_size,
        "mm_projector_type": "mlp2x_gelu",
        "mm_vision_tower": SIGLIP_ID,
        "mm_vision_select_layer": -2,
        "mm_vision_select_feature": "patch",
        "mm_spatial_pool_stride": model.config.pool_stride,
        "mm_spatial_pool_mode": "bilinear",
        "mm_patch_merge_type": "flat",
        "mm_newline_position": "one_token",
        "mm_use_im_start_end": False,
        "mm_use_im_patch_token": False,
        "mm_tunable_parts": "mm_mlp_adapter,mm_language_model",
        "tokenizer_model_max_length": 32768,
        "tokenizer_padding_side": "right",
        "use_mm_proj": True,
    }
    if with_star:
        config.update({"use_graph_attention": True, "graph_sprels": True})
    return config


def llava_qwen_tensors(model: TagaVLMForConditionalGeneration, with_star: bool) -> dict[str, torch.Tensor]:
    """Tensor names of a LLaVA-NeXT Qwen checkpoint; sprel_linear applied to +D (weight sign flipped)."""
    tensors: dict[str, torch.Tensor] = {}
    for key, value in model.state_dict().items():
        value = value.detach().clone().contiguous()
        if key.startswith("model.language_model."):
            name = "model." + key[len("model.language_model."):]
            if "star_proj" in name:
                if not with_star:
                    continue
                name = name.replace("star_proj", "sprel_linear")
                value = -value if name.endswith("weight") else value
            tensors[name] = value
        elif key.startswith("model.vision_tower."):
            tensors[LLAVA_VISION + key[len("model.vision_tower."):]] = value
        elif key.startswith("model.multi_modal_projector.linear_1."):
            tensors["model.mm_projector.0." + key.rsplit(".", 1)[1]] = value
        elif key.startswith("model.multi_modal_projector.linear_2."):
            tensors["model.mm_projector.2." + key.rsplit(".", 1)[1]] = value
        elif key == "model.image_newline":
            tensors["model.image_newline"] = value
        elif key == "lm_head.weight":
            tensors["lm_head.weight"] = value
        else:
            raise AssertionError(f"writer does not know {key}")
    # LLaVA-NeXT keeps SigLIP's post-layernorm in the checkpoint although it never applies it.
    hidden = model.config.vision_config.hidden_size
    tensors[LLAVA_VISION + "post_layernorm.weight"] = torch.randn(hidden)
    tensors[LLAVA_VISION + "post_layernorm.bias"] = torch.randn(hidden)
    return tensors


def write_sharded(folder: Path, tensors: dict[str, torch.Tensor], shards: int, pickle: bool) -> None:
    keys = sorted(tensors)
    weight_map = {}
    for index in range(shards):
        name = (
            f"pytorch_model-{index + 1:05d}-of-{shards:05d}.bin"
            if pickle
            else f"model-{index + 1:05d}-of-{shards:05d}.safetensors"
        )
        shard = {key: tensors[key] for key in keys[index::shards]}
        if pickle:
            torch.save(shard, folder / name)
        else:
            save_file(shard, str(folder / name), metadata={"format": "pt"})
        weight_map.update({key: name for key in shard})
    total = sum(t.numel() * t.element_size() for t in tensors.values())
    index_name = "pytorch_model.bin.index.json" if pickle else "model.safetensors.index.json"
    (folder / index_name).write_text(json.dumps({"metadata": {"total_size": total}, "weight_map": weight_map}))


def write_llava_qwen(model, folder: Path, with_star=True, shards=2, pickle=False, tensors=None) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(llava_qwen_config(model, with_star), indent=2))
    write_sharded(folder, tensors if tensors is not None else llava_qwen_tensors(model, with_star), shards, pickle)
    tiny_tokenizer().save_pretrained(str(folder))
    return folder


# --- (a) authors' TagaVLM llava_qwen ------------------------------------------------------------


def test_authors_llava_qwen_sharded_safetensors_loads_to_same_logits(tmp_path):
    writer = build()
    folder = write_llava_qwen(writer, tmp_path / "tagavlm_release")
    assert detect_format(folder) is CheckpointFormat.LLAVA_QWEN
    model, tokenizer = load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    assert model.config.tokens_per_image == writer.config.tokens_per_image
    assert model.config.vision_config.num_hidden_layers == writer.config.vision_config.num_hidden_layers
    assert (logits(model) - logits(writer)).abs().max() <= EXACT
    assert tokenizer is not None and tokenizer.encode("a<image>", add_special_tokens=False)[-1] == IMG


def test_sprel_sign_is_converted(tmp_path):
    """Without the sign flip the model differs: the equality above is not vacuous."""
    writer = build()
    tensors = llava_qwen_tensors(writer, with_star=True)
    for key in [k for k in tensors if k.endswith("sprel_linear.weight")]:
        tensors[key] = -tensors[key]  # written in OUR convention by mistake
    model, _ = load_tagavlm(
        write_llava_qwen(writer, tmp_path / "wrong_sign", tensors=tensors), vision_overrides=TINY_VISION_HEADS
    )
    assert (logits(model) - logits(writer)).abs().max() > 1e-3


def test_llava_qwen_bin_shards_load_with_weights_only(tmp_path):
    writer = build()
    folder = write_llava_qwen(writer, tmp_path / "bin", shards=3, pickle=True)
    model, _ = load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    assert (logits(model) - logits(writer)).abs().max() <= EXACT


class NotATensor:
    """A pickled object a weights-only unpickler must refuse."""


def test_pickle_with_arbitrary_objects_is_refused(tmp_path):
    writer = build()
    folder = write_llava_qwen(writer, tmp_path / "evil", shards=1, pickle=True)
    shard = next(folder.glob("pytorch_model-*.bin"))
    payload = torch.load(shard, weights_only=True)
    payload["payload"] = NotATensor()
    torch.save(payload, shard)
    with pytest.raises(CheckpointError, match=r"weights_only=True"):
        load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)


def test_checkpoint_holding_the_last_siglip_layer_drops_it(tmp_path, caplog):
    writer = build()
    tensors = llava_qwen_tensors(writer, with_star=True)
    last = writer.config.vision_config.num_hidden_layers - 1  # the layer select_layer=-2 never uses
    for key in [k for k in tensors if k.startswith(LLAVA_VISION + "encoder.layers.0.")]:
        tensors[key.replace("encoder.layers.0.", f"encoder.layers.{last}.")] = torch.randn_like(tensors[key])
    folder = write_llava_qwen(writer, tmp_path / "full_tower", tensors=tensors)
    with caplog.at_level(logging.INFO, logger="tagavlm_plugin.checkpoints"):
        model, _ = load_tagavlm(
            folder, vision_overrides=TINY_VISION_HEADS, full_vision_layers=writer.config.vision_config.num_hidden_layers
        )
    assert f"encoder.layers.{last}." in caplog.text and "never uses" in caplog.text
    assert (logits(model) - logits(writer)).abs().max() <= EXACT


def test_missing_and_mis_shaped_tensors_are_all_named(tmp_path):
    writer = build()
    tensors = llava_qwen_tensors(writer, with_star=True)
    del tensors["model.layers.1.mlp.up_proj.weight"]
    del tensors["model.mm_projector.2.bias"]
    tensors["model.layers.0.self_attn.o_proj.weight"] = torch.zeros(3, 3)
    folder = write_llava_qwen(writer, tmp_path / "broken", tensors=tensors)
    with pytest.raises(CheckpointError) as error:
        load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    message = str(error.value)
    assert "model.language_model.layers.1.mlp.up_proj.weight" in message
    assert "model.multi_modal_projector.linear_2.bias" in message
    assert "model.language_model.layers.0.self_attn.o_proj.weight: checkpoint (3, 3)" in message


def test_unexpected_tensors_error_or_warn(tmp_path, caplog):
    writer = build()
    tensors = llava_qwen_tensors(writer, with_star=True)
    tensors["model.mm_resampler.weight"] = torch.zeros(2)
    folder = write_llava_qwen(writer, tmp_path / "extra", tensors=tensors)
    with pytest.raises(CheckpointError, match=r"unexpected tensors \(1\): \['model.mm_resampler.weight'\]"):
        load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    with caplog.at_level(logging.WARNING, logger="tagavlm_plugin.checkpoints"):
        model, _ = load_tagavlm(folder, allow_unexpected=True, vision_overrides=TINY_VISION_HEADS)
    assert "model.mm_resampler.weight" in caplog.text
    assert (logits(model) - logits(writer)).abs().max() <= EXACT


# --- (b) LLaVA-OneVision base in the same layout -------------------------------------------------


def test_onevision_base_without_star_starts_at_zero_with_a_log_line(tmp_path, caplog):
    writer = build(star_std=None)  # a base model: zero STAR == no STAR
    folder = write_llava_qwen(writer, tmp_path / "ov_base", with_star=False, shards=1)
    with caplog.at_level(logging.INFO, logger="tagavlm_plugin.checkpoints"):
        model, _ = load_tagavlm(folder, vision_overrides=TINY_VISION_HEADS)
    assert "no STAR tensors" in caplog.text and "init='zero'" in caplog.text
    for layer in model.language_model.layers:
        assert torch.count_nonzero(layer.self_attn.star_proj.weight) == 0
        assert torch.count_nonzero(layer.self_attn.star_proj.bias) == 0
    assert (logits(model) - logits(writer)).abs().max() <= EXACT
    normal, _ = load_tagavlm(folder, star_init="normal", vision_overrides=TINY_VISION_HEADS)
    assert torch.count_nonzero(normal.language_model.layers[0].self_attn.star_proj.weight) > 0


# --- (c) transformers-native LlavaOnevisionForConditionalGeneration --------------------------------


def test_hf_llava_onevision_loads_to_the_stock_logits(tmp_path):
    ours = build(star_std=None, pool_stride=2)
    config = ours.config
    stock_config = LlavaOnevisionConfig(
        vision_config=config.vision_config.to_dict(),
        text_config=config.text_config.to_dict(),
        vision_feature_layer=-2,
        vision_feature_select_strategy="full",
        image_token_index=IMG,
        video_token_index=IMG - 1,
        tie_word_embeddings=False,
    )
    torch.manual_seed(5)
    stock = LlavaOnevisionForConditionalGeneration(stock_config).eval()
    stock.save_pretrained(tmp_path / "hf_ov")
    assert detect_format(tmp_path / "hf_ov") is CheckpointFormat.HF_LLAVA_ONEVISION
    model, tokenizer = load_tagavlm(tmp_path / "hf_ov", pool_stride=2)
    assert tokenizer is None
    inputs = batch()
    tokens = model.config.tokens_per_image
    rows = []
    for ids in inputs["input_ids"].tolist():
        row = [t for token in ids for t in ([IMG - 1] * tokens if token == IMG else [token])]
        rows.append(row)
    width = max(map(len, rows))
    stock_ids = torch.tensor([[PAD_ID] * (width - len(r)) + r for r in rows])
    stock_mask = (stock_ids != PAD_ID).long()
    with torch.no_grad():
        ours_out = model(**inputs)
        theirs = stock(
            input_ids=stock_ids,
            attention_mask=stock_mask,
            position_ids=position_ids_from_mask(stock_mask, width),
            pixel_values_videos=inputs["pixel_values"][:, None],
        ).logits
    assert torch.equal(ours_out.attention_mask, stock_mask)
    valid = stock_mask.bool()
    assert (ours_out.logits[valid] - theirs[valid]).abs().max() <= EXACT


# --- (d) our own format, convert, CLI ---------------------------------------------------------------


def test_own_format_round_trip_sharded(tmp_path):
    writer = build()
    writer.save_pretrained(tmp_path / "ours", max_shard_size="100KB")
    assert (tmp_path / "ours" / "model.safetensors.index.json").is_file()
    assert detect_format(tmp_path / "ours") is CheckpointFormat.TAGAVLM
    model, _ = load_tagavlm(tmp_path / "ours")
    assert torch.equal(logits(model), logits(writer))
    reloaded = TagaVLMForConditionalGeneration.from_pretrained(tmp_path / "ours").eval()
    assert torch.equal(logits(reloaded), logits(writer))


def test_convert_llava_qwen_then_load_ours(tmp_path):
    writer = build()
    source = write_llava_qwen(writer, tmp_path / "src")
    converted = convert_checkpoint(source, tmp_path / "dst", vision_overrides=TINY_VISION_HEADS)
    assert converted is CheckpointFormat.LLAVA_QWEN
    assert detect_format(tmp_path / "dst") is CheckpointFormat.TAGAVLM
    model, tokenizer = load_tagavlm(tmp_path / "dst")
    assert tokenizer is not None
    assert (logits(model) - logits(writer)).abs().max() <= EXACT
    with pytest.raises(CheckpointError, match="already holds a checkpoint"):
        convert_checkpoint(source, tmp_path / "dst")


def run_convert_cli(argv: list[str]) -> int:
    """``tagavlm convert ...`` through its own subparser (the full CLI may hold others' commands)."""
    parser = argparse.ArgumentParser(prog="tagavlm")
    add_convert_command(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def test_cli_convert(tmp_path, capsys):
    assert "harness_adapters.cli.convert:add_convert_command" in SUBCOMMANDS
    writer = build()
    source = write_llava_qwen(writer, tmp_path / "src", with_star=False)
    argv = ["convert", str(source), str(tmp_path / "out"), "--dtype", "bfloat16", "--vision-num-heads", "4"]
    assert run_convert_cli(argv) == 0
    assert "converted llava_qwen checkpoint" in capsys.readouterr().out
    model, _ = load_tagavlm(tmp_path / "out")
    assert model.dtype == torch.bfloat16
    with pytest.raises(ConfigError, match="SRC: folder not found"):  # refused before the imports; exit 2
        run_convert_cli(["convert", str(tmp_path / "nowhere"), str(tmp_path / "x")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(CheckpointError, match="no config.json"):  # a folder that is not a checkpoint
        run_convert_cli(["convert", str(tmp_path / "empty"), str(tmp_path / "y")])


def test_unknown_layout_is_named(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"model_type": "bert", "architectures": ["BertModel"]}))
    with pytest.raises(CheckpointError, match="unknown checkpoint layout.*'bert'"):
        load_tagavlm(tmp_path)


# --- (e) bad files: every refusal names the file / tensor / field ----------------------------------


def saved(folder: Path, **overrides) -> Path:
    build(**overrides).save_pretrained(folder)
    return folder


def rewrite_tensors(folder: Path, edit) -> None:
    from safetensors.torch import load_file

    tensors = load_file(folder / "model.safetensors")
    edit(tensors)
    save_file(tensors, folder / "model.safetensors", metadata={"format": "pt"})


def test_garbage_and_truncated_safetensors_are_named(tmp_path):
    folder = saved(tmp_path / "ckpt")
    weights = folder / "model.safetensors"
    good = weights.read_bytes()
    for bad in (b"not a safetensors file" * 4, good[:1000], good[:-1000]):
        weights.write_bytes(bad)
        with pytest.raises(CheckpointError, match=r"model\.safetensors is not a readable safetensors file"):
            load_tagavlm(folder)


def test_non_json_shard_index_and_tokenizer_are_named(tmp_path):
    folder = saved(tmp_path / "ckpt")
    index = folder / "model.safetensors.index.json"
    index.write_text("{oops", encoding="utf-8")
    with pytest.raises(CheckpointError, match=r"model\.safetensors\.index\.json is not valid JSON"):
        load_tagavlm(folder)
    index.write_text(json.dumps({"weight_map": {"lm_head.weight": "../elsewhere.safetensors"}}), encoding="utf-8")
    with pytest.raises(CheckpointError, match="not file names"):
        load_tagavlm(folder)
    index.unlink()
    (folder / "tokenizer.json").write_bytes(b"\xff\xfe garbage")
    with pytest.raises(CheckpointError, match=r"tokenizer\.json is not valid JSON"):
        load_tagavlm(folder)
    (folder / "tokenizer.json").write_text(json.dumps({"version": "1.0"}), encoding="utf-8")
    with pytest.raises(CheckpointError, match="tokenizer files in .* cannot be loaded"):
        load_tagavlm(folder)


@pytest.mark.parametrize("edit, match", [
    (lambda c: c["text_config"].update(hidden_size="big"),
     r"config\.json: bad model config: .*'hidden_size' expected int"),
    (lambda c: c.update(vision_config=[1, 2]), r"config\.json: vision_config must be a JSON object"),
    (lambda c: c["text_config"].update(hidden_size=-4),
     r"config\.json: the config describes a model that cannot be built"),
])
def test_config_field_of_the_wrong_type_or_value_names_config_json(tmp_path, edit, match):
    folder = saved(tmp_path / "ckpt")
    config = json.loads((folder / "config.json").read_text())
    edit(config)
    (folder / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointError, match=match):
        load_tagavlm(folder)


def test_integer_and_non_finite_tensors_are_refused_naming_them(tmp_path):
    folder = saved(tmp_path / "ckpt")
    norm = "model.language_model.norm.weight"

    def poison(tensors):
        tensors[norm] = tensors[norm].clone()
        tensors[norm][0], tensors[norm][1] = float("nan"), float("inf")
        tensors["lm_head.weight"] = tensors["lm_head.weight"].long()

    rewrite_tensors(folder, poison)
    with pytest.raises(CheckpointError) as info:
        load_tagavlm(folder)
    message = str(info.value)
    assert "non-float tensors where the model holds floats (1): ['lm_head.weight: int64']" in message
    assert f"tensors with NaN or inf values (1): ['{norm} (2 of " in message


def _used_folder(dst: Path) -> Path:
    dst.mkdir()
    (dst / "old_shard.safetensors").write_bytes(b"x")
    return dst


def _a_file(dst: Path) -> Path:
    dst.write_text("a file")
    return dst


@pytest.mark.parametrize("make_dst, match", [
    (_used_folder, r"destination .*dst is not empty \(1 entries: old_shard.safetensors\)"),
    (_a_file, "destination .*dst is a file, not a folder"),
    (lambda dst: _a_file(dst) / "sub", "destination .*sub lies under .*dst, which is a file"),
])
def test_convert_refuses_a_used_or_impossible_destination_before_loading(tmp_path, make_dst, match):
    source = saved(tmp_path / "src")
    dst = make_dst(tmp_path / "dst")
    before = {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    with pytest.raises(ConfigError, match=match):
        convert_checkpoint(source, dst)
    assert {p: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()} == before


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without CUDA")
def test_unavailable_device_is_refused_before_the_weights_are_read(tmp_path):
    folder = saved(tmp_path / "ckpt")
    (folder / "model.safetensors").write_bytes(b"never read")
    expected = r"device: 'cuda' is not available .*available: cpu.*agent_options\.device=cpu"
    with pytest.raises(ConfigError, match=expected):
        load_tagavlm(folder, device="cuda")
