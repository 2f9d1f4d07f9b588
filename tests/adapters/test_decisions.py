"""``tagavlm decisions``: teacher-forced decision accuracy, its bookkeeping and its CLI."""
from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from harness_adapters.analysis import decisions
from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, r2r_split_source
from harness_adapters.cli import main
from harness_adapters.synthetic import RenderConfig, WorldConfig, generate_world
from tagavlm_plugin.image_stores import open_image_store
from tagavlm_plugin.modeling import TagaVLMForConditionalGeneration
from tagavlm_plugin.presets import tiny_config, tiny_tokenizer
from tagavlm_plugin.prompt import PromptConfig

WORLD = WorldConfig(seed=3, seen_houses=2, unseen_houses=1, train_paths_per_house=3, val_paths_per_house=2,
                    render=RenderConfig(view_width=32, view_height=24, skybox_face=24))
PROMPT = PromptConfig(system_prompt="Navigate.")
SAMPLES = 100
"""More than the samples of 2 instructions: every sample is probed, so stops and moves are both there."""


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("decisions")
    world = generate_world(root / "world", WORLD)
    sap = root / "sap"
    build_sap(SapBuildConfig(sources=(r2r_split_source(world.root, "train"),), max_instructions=2), sap)
    torch.manual_seed(0)
    model = TagaVLMForConditionalGeneration(tiny_config(star_init="normal")).eval()
    store = open_image_store(world.image_store_config(cache_size=256))
    yield world, sap, model, tiny_tokenizer(), store
    store.close()


def _probe(setup, **kwargs):
    world, sap, model, tokenizer, store = setup
    return decisions.probe_decisions(model, tokenizer, store, [sap], "train", PROMPT, max_samples=SAMPLES,
                                     rooms=decisions.room_lookup(world.root), **kwargs)


def test_counts_add_up_and_are_deterministic(setup):
    report = _probe(setup)
    _, sap, _, _, _ = setup
    total = sum(1 for _ in (sap / "samples.jsonl").open())
    assert list(report.counts) == list(decisions.DEFAULT_MODES) and report.samples == total
    for mode, kinds in report.counts.items():
        assert kinds["stop"].n + kinds["move"].n == total, mode
        assert kinds["move_cross_room"].n + kinds["move_within_room"].n == kinds["move"].n
        for c in kinds.values():
            assert 0 <= c.correct <= c.n and (c.n == 0 or 0 < c.chance <= c.n)
    assert report.counts["images"]["stop"].n > 0 and report.counts["images"]["move"].n > 0
    assert _probe(setup).to_json() == report.to_json()
    table = report.markdown()
    assert table.splitlines()[0] == "| decision | n | images | blank | no_distances | chance |"
    assert "| move_within_room |" in table or "| move_cross_room |" in table


def test_the_label_is_what_is_counted(setup, monkeypatch):
    # a scorer that always prefers the first valid answer (stop) is right on every stop and wrong on every move
    def stop_first(model, batch, blank, no_distances):
        return [-float(i) for i in range(batch.input_ids.shape[0])]

    monkeypatch.setattr(decisions, "_answer_log_probs", stop_first)
    report = _probe(setup, modes=["images"])
    counts = report.counts["images"]
    assert counts["stop"].correct == counts["stop"].n > 0
    assert counts["move"].correct == 0 and counts["move"].n > 0


def test_blank_mode_changes_the_inputs_the_model_sees(setup):
    world, sap, model, tokenizer, store = setup
    seen = []
    original = model.forward

    def spy(*args, **kwargs):
        seen.append(float(kwargs["pixel_values"].abs().sum()))
        return original(*args, **kwargs)

    model.forward = spy
    try:
        _probe(setup, modes=["blank"])
        assert seen and all(total == 0.0 for total in seen)
        seen.clear()
        _probe(setup, modes=["images"])
        assert seen and all(total > 0.0 for total in seen)
    finally:
        del model.forward


def test_no_instruction_mode_empties_only_the_instruction(setup, monkeypatch):
    world, sap, model, tokenizer, store = setup
    calls = []
    original = decisions._answer_log_probs

    def spy(model_, batch, blank, no_distances):
        rows = [tokenizer.decode(row[row >= 0].tolist()) for row in batch.input_ids]
        calls.append((rows, batch.labels.clone()))
        return original(model_, batch, blank, no_distances)

    monkeypatch.setattr(decisions, "_answer_log_probs", spy)
    report = decisions.probe_decisions(model, tokenizer, store, [sap], "train", PROMPT, max_samples=3,
                                       modes=["images", "no_instruction"])
    assert len(calls) % 2 == 0 and calls
    for (with_text, labels), (bare, bare_labels) in zip(calls[0::2], calls[1::2]):
        assert all("<nav></nav>" not in row for row in with_text)
        assert all("<nav></nav>" in row for row in bare)
        # the same answers, and the same text after the instruction (map, nodes, order)
        assert [row.split("</nav>", 1)[1] for row in with_text] == [row.split("</nav>", 1)[1] for row in bare]
        assert torch.equal(labels[labels >= 0], bare_labels[bare_labels >= 0])
    for kind in ("stop", "move"):
        assert report.counts["images"][kind].n == report.counts["no_instruction"][kind].n
    assert "| decision | n | images | no_instruction | chance |" in report.markdown()


def test_bad_arguments_are_named(setup):
    with pytest.raises(ValueError, match="modes"):
        _probe(setup, modes=["eyes"])
    with pytest.raises(ValueError, match="max_samples"):
        world, sap, model, tokenizer, store = setup
        decisions.probe_decisions(model, tokenizer, store, [sap], "train", PROMPT, max_samples=0)
    assert decisions.room_lookup(Path("/nonexistent")) is None


def test_cli_writes_the_report(setup, tmp_path, capsys):
    world, sap, model, tokenizer, store = setup
    checkpoint = tmp_path / "ckpt"
    model.save_pretrained(str(checkpoint))
    tokenizer.save_pretrained(str(checkpoint))
    out = tmp_path / "decisions.json"
    code = main(["decisions", "--checkpoint", str(checkpoint), "--data-dir", str(world.root), "--split", "val_unseen",
                 "--samples", "4", "--max-instructions", "2", "--modes", "images", "--output", str(out),
                 "--set", "prompt.system_prompt=Navigate."])
    assert code == 0
    saved = json.loads(out.read_text())
    assert saved["split"] == "val_unseen" and saved["samples"] == 4
    assert set(saved["accuracy"]) == {"images"}
    assert "| decision |" in capsys.readouterr().out
    assert main(["decisions", "--checkpoint", str(tmp_path / "missing"), "--data-dir", str(world.root)]) == 2
    assert main(["decisions", "--checkpoint", str(checkpoint), "--data-dir", str(world.root), "--modes", "eyes"]) == 2
    assert "eyes not in images, blank, no_distances, no_instruction" in capsys.readouterr().err
    assert main(["decisions", "--checkpoint", str(checkpoint), "--data-dir", str(tmp_path)]) == 2


CUDA = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")


@pytest.mark.parametrize("device, dtype", [("cpu", "float32"), ("cpu", "bfloat16"),
                                           pytest.param("cuda", "bfloat16", marks=CUDA)])
def test_cli_choices_are_the_agents_constrained_decoders_on_that_dtype(setup, tmp_path, monkeypatch, device, dtype):
    """``tagavlm decisions --device cpu --dtype D`` counts as correct exactly the samples on which the
    agent's own decoder (``ConstrainedDecoder``: ``AnswerScorer`` with a KV cache, the model in D) picks
    the label; and, sample by sample, decisions' scorer picks what that decoder picks."""
    import dataclasses

    from harness_adapters.demo.pipeline import load_demo_config
    from tagavlm_plugin.agent import TORCH_DTYPES
    from tagavlm_plugin.checkpoints import load_tagavlm
    from tagavlm_plugin.decoding import ConstrainedDecoder, DecodingContext
    from tagavlm_plugin.prompt import ANSWER_END
    from tagavlm_plugin.training.collator import SapCollator
    from tagavlm_plugin.training.dataset import SapDataset

    world, _, model, tokenizer, store = setup
    checkpoint = tmp_path / "ckpt"
    model.save_pretrained(str(checkpoint))
    tokenizer.save_pretrained(str(checkpoint))
    overrides = ["prompt.system_prompt=Navigate."]
    out = tmp_path / "decisions.json"
    seen = set()
    original = decisions._answer_log_probs

    def spy(model_, batch, blank, no_distances):
        seen.add((next(model_.parameters()).dtype, str(next(model_.parameters()).device)))
        return original(model_, batch, blank, no_distances)

    monkeypatch.setattr(decisions, "_answer_log_probs", spy)
    assert main(["decisions", "--checkpoint", str(checkpoint), "--data-dir", str(world.root), "--split", "val_unseen",
                 "--samples", str(SAMPLES), "--max-instructions", "2", "--modes", "images", "--output", str(out),
                 "--device", device, "--dtype", dtype, "--no-progress", *(f"--set={o}" for o in overrides)]) == 0
    counted = json.loads(out.read_text())["accuracy"]["images"]
    monkeypatch.setattr(decisions, "_answer_log_probs", original)
    on = str(torch.device(device, 0) if device == "cuda" else torch.device(device))
    assert seen == {(TORCH_DTYPES[dtype], on)}  # the model the CLI scored with is in --dtype on --device

    sap = tmp_path / "sap"
    build_sap(SapBuildConfig(sources=(r2r_split_source(world.root, "val_unseen"),), max_instructions=2), sap)
    loaded, _ = load_tagavlm(checkpoint, torch_dtype=TORCH_DTYPES[dtype], device=device)
    loaded = loaded.to(device)
    assert next(loaded.parameters()).dtype == TORCH_DTYPES[dtype]
    collator = SapCollator.for_model(tokenizer, loaded.config, store, max_length=1 << 20)
    processor = collator.processor
    decoder = ConstrainedDecoder(DecodingContext(
        model=loaded, tokenizer=tokenizer, processor=processor, device=torch.device(device),
        vocab_limit=int(loaded.config.text_config.vocab_size), end_id=tokenizer.convert_tokens_to_ids("<|im_end|>"),
        pad_id=int(processor.pad_token_id), suppressed=[],
        answer_tokens=lambda a: processor.encode_text(a + ANSWER_END)))
    dataset = SapDataset([sap], load_demo_config(None, overrides).prompt)
    right = {"stop": [0, 0], "move": [0, 0]}
    try:
        assert len(dataset) <= SAMPLES  # every sample is probed: the counts do not depend on the draw
        for index in range(len(dataset)):
            example = dataset[index]
            prompt = example.prompt
            inputs = collator([dataclasses.replace(example, answer="")]).model_inputs(device)  # the prompt alone
            inputs["pixel_values"] = inputs["pixel_values"].to(loaded.dtype)
            with torch.no_grad():
                chosen = decoder.decide(inputs, [prompt])[0][0]
            targets = list(prompt.valid_targets.values())
            answers = [prompt.answer_text(t) for t in targets]
            variants = [dataclasses.replace(example, answer=a) for a in answers]
            scores = decisions._answer_log_probs(loaded, collator(variants), False, False)
            best = max(range(len(answers)), key=lambda i: (scores[i], -i))
            assert prompt.answer_text(prompt.valid_actions[chosen]) == answers[best], (index, dtype)
            kind = "stop" if targets[answers.index(example.answer)] is None else "move"
            right[kind][0] += 1
            right[kind][1] += int(answers[best] == example.answer)
    finally:
        dataset.close()
    for kind, (n, correct) in right.items():
        assert counted[kind]["n"] == n and counted[kind]["accuracy"] == pytest.approx(correct / n), kind


def test_cli_device_and_dtype_are_checked_before_loading(setup, tmp_path, capsys):
    from harness_adapters.cli.decisions import DTYPES
    from tagavlm_plugin.agent import TORCH_DTYPES

    assert list(DTYPES) == list(TORCH_DTYPES)
    world = setup[0]
    base = ["decisions", "--checkpoint", str(tmp_path / "missing"), "--data-dir", str(world.root)]
    assert main([*base, "--device", "gpu0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("tagavlm decisions: error: --device: 'gpu0' is not a torch device") and err.count("\n") == 1
    if not torch.cuda.is_available():
        assert main([*base, "--device", "cuda"]) == 2
        assert capsys.readouterr().err == ("tagavlm decisions: error: --device cuda: CUDA is not available on this "
                                           "machine (use --device cpu)\n")
    with pytest.raises(SystemExit):
        main([*base, "--dtype", "float64"])  # argparse's choices: exit 2 with the usage line
    assert "invalid choice: 'float64'" in capsys.readouterr().err
