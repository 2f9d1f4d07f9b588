"""R2R training is unchanged by the grounding samples: the loss of a fixed-seed tiny run, and the
collated tensors of R2R navigation samples, equal the values recorded before grounding existed."""
from __future__ import annotations

import hashlib
from pathlib import Path

import pytest
import torch
from transformers import AutoTokenizer

from sap_test_helpers import TEST_PROMPT, TINY_MAX_POSITIONS, read_metrics, train_config_dict, train_to_end
from tagavlm_plugin.config_utils import from_dict
from tagavlm_plugin.image_stores import ImageStoreConfig, open_image_store
from tagavlm_plugin.presets import tiny_config
from tagavlm_plugin.tokenization import image_token_id
from tagavlm_plugin.training.collator import SapCollator
from tagavlm_plugin.training.config import TrainConfig
from tagavlm_plugin.training.dataset import SapDataset

R2R_LOSSES = [6.245110296433972, 5.805572509765625, 4.865388997395834, 4.376021728515625]
"""``metrics.jsonl`` losses of the 4-step tiny run on the R2R fixture, recorded at 5cb1f9c (before
grounding samples), one CPU thread, float32."""
R2R_BATCH_SHA256 = "c0d16f49ed11a61e2d141f0075336b150fb47bd750e64964a5666be5a5757bcf"
"""SHA-256 over the collated tensors of every R2R fixture sample in one batch, recorded at 5cb1f9c."""


def _batch_digest(batch) -> str:
    digest = hashlib.sha256()
    for tensor in (batch.input_ids, batch.attention_mask, batch.labels, batch.pixel_values, batch.node_distances):
        digest.update(str(tuple(tensor.shape)).encode() + str(tensor.dtype).encode())
        digest.update(tensor.contiguous().numpy().tobytes())
    digest.update(f"{batch.answer_width},{batch.num_target_tokens}".encode())
    return digest.hexdigest()


def test_r2r_batches_are_the_recorded_tensors(sap_dir: Path, views_dir: Path, tokenizer_dir: Path):
    tokenizer = AutoTokenizer.from_pretrained(str(tokenizer_dir))
    config = tiny_config(text={"vocab_size": len(tokenizer), "max_position_embeddings": TINY_MAX_POSITIONS},
                         image_token_id=image_token_id(tokenizer), star_init="normal")
    store = open_image_store(ImageStoreConfig(kind="views", path=views_dir, ext="png"))
    collator = SapCollator.for_model(tokenizer, config, store, TINY_MAX_POSITIONS)
    dataset = SapDataset([sap_dir], TEST_PROMPT)
    digest = _batch_digest(collator([dataset[i] for i in range(len(dataset))]))
    assert digest == R2R_BATCH_SHA256


@pytest.mark.skipif(torch.accelerator.is_available(), reason="the recorded losses are CPU float32 ones")
def test_r2r_losses_are_the_recorded_ones(tmp_path, sap_dir, views_dir, tokenizer_dir):
    cfg = from_dict(TrainConfig, train_config_dict(tmp_path / "run", sap_dir, views_dir, tokenizer_dir))
    train_to_end(cfg)
    losses = [m["loss"] for m in read_metrics(tmp_path / "run")]
    # Within 1e-4 relative, not bit for bit: another CPU's kernels may round float32 differently, while
    # any change to what R2R samples train on moves these losses by far more.
    assert losses == pytest.approx(R2R_LOSSES, rel=1e-4)
