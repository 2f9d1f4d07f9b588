"""Fixtures of the training tests: a few real R2R SAP samples, a view folder of tiny coloured
images for them, and a tiny tokenizer trained on their prompts (helpers: ``sap_test_helpers``)."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))

from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, r2r_split_source  # noqa: E402
from sap_test_helpers import SAP_INSTRUCTIONS, TEST_PROMPT, TINY_VOCAB, VIEW_IMAGE_SIZE, colour_of  # noqa: E402
from tagavlm_plugin.constants import NUM_VIEWS  # noqa: E402
from tagavlm_plugin.prompt import build_prompt  # noqa: E402
from tagavlm_plugin.topo_map import TopoMap  # noqa: E402
from tagavlm_plugin.training.samples import iter_samples  # noqa: E402


@pytest.fixture(scope="session")
def sap_dir(tmp_path_factory, data_dir: Path) -> Path:
    """SAP samples of the first instructions of real R2R train."""
    out = tmp_path_factory.mktemp("sap") / "r2r_train_head"
    build_sap(SapBuildConfig(sources=(r2r_split_source(data_dir, "train"),), max_instructions=SAP_INSTRUCTIONS), out)
    return out


@pytest.fixture(scope="session")
def views_dir(tmp_path_factory, sap_dir: Path) -> Path:
    """MapGPT-layout view folder (``{scan}/{vp}/{ix}.png``) for every node of the SAP fixture."""
    root = tmp_path_factory.mktemp("views")
    seen: set[tuple[str, str]] = set()
    for sample in iter_samples(sap_dir):
        for vp in sample.node_order:
            seen.add((sample.scan, vp))
    for scan, vp in sorted(seen):
        folder = root / scan / vp
        folder.mkdir(parents=True)
        for ix in range(NUM_VIEWS):
            Image.new("RGB", VIEW_IMAGE_SIZE, colour_of(scan, vp, ix)).save(folder / f"{ix}.png")
    return root


@pytest.fixture(scope="session")
def tokenizer_dir(tmp_path_factory, sap_dir: Path) -> Path:
    """A tiny BPE tokenizer trained on the fixture's prompts and answers, saved to a folder."""
    from tagavlm_plugin.tokenization import train_tiny_tokenizer

    texts = []
    for sample in iter_samples(sap_dir):
        prompt = build_prompt(sample.instruction, TopoMap.from_dict(sample.graph), TEST_PROMPT)
        texts += [prompt.text, prompt.answer_text(sample.label_viewpoint)]
    tokenizer = train_tiny_tokenizer(texts, vocab_size=TINY_VOCAB)
    out = tmp_path_factory.mktemp("tokenizer")
    tokenizer.save_pretrained(str(out))
    return out


