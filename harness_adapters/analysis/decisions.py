"""Teacher-forced decision accuracy of a checkpoint on SAP samples (``tagavlm decisions``).

Closed-loop success rates on a few hundred episodes move by several points between runs that differ
only in luck, so they are a poor guide when a model is being improved. This probe asks the model the
single-step questions it was trained on — the prompt of a ground-truth prefix, answered by every
answer of its valid action space — and counts how often the best-scored answer is the label. The
score of an answer is the summed log-probability of its tokens after the prompt, exactly what the
agent's constrained decoding compares, so an answer the agent would pick is the answer counted here.
The scorer is the agent's (``tagavlm_plugin.decoding.AnswerScorer``, the constrained decoder's):
``tagavlm decisions --device --dtype`` puts the model on any device in float32, bfloat16 or float16,
and answers are scored in float32 whatever the weights' dtype, as in the agent.

Each decision is counted once per *mode*: ``images`` (as trained), ``blank`` (every node image
replaced by black pixels: how much of the accuracy the images carry), ``no_distances`` (all node
distances zero: how much STAR-Att's input carries) and ``no_instruction`` (the prompt rebuilt with an
empty instruction, ``<nav></nav>``: how much the instruction carries; the map, node order and answers
are unchanged). Decisions are split into ``stop`` (the label is
stop) and ``move``; on a synthetic world (``world.json`` with floor plans) moves are split further
into ``move_cross_room`` and ``move_within_room``. ``chance`` is the mean of 1 / (valid answers).

    tagavlm decisions --checkpoint CKPT --data-dir .cache/demo/world/FINGERPRINT --split val_unseen

or :func:`probe_checkpoint` / :func:`probe_decisions` from Python.
"""
from __future__ import annotations

import dataclasses
import random
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

MODES = ("images", "blank", "no_distances", "no_instruction")
"""What the model sees: as trained, all images black, all node distances zero, an empty instruction."""
DEFAULT_MODES = ("images", "blank", "no_distances")
"""The modes of ``tagavlm decisions`` unless ``--modes`` names others."""
KINDS = ("stop", "move", "move_cross_room", "move_within_room", "object")
"""Decision kinds counted; ``object``: a REVERIE grounding sample (which visible object is the target)."""


@dataclass
class DecisionCounts:
    """Decisions of one kind in one mode."""

    n: int = 0
    correct: int = 0
    chance: float = 0.0
    """Sum of 1 / (valid answers) over the decisions (divide by ``n`` for the chance rate)."""

    def add(self, correct: bool, num_answers: int) -> None:
        self.n += 1
        self.correct += int(correct)
        self.chance += 1.0 / num_answers

    def to_json(self) -> dict[str, Any]:
        return {"n": self.n, "accuracy": self.correct / self.n if self.n else None,
                "chance": self.chance / self.n if self.n else None}


@dataclass
class DecisionReport:
    """Accuracy per mode and decision kind; ``to_json()`` is what the CLI writes."""

    split: str
    samples: int
    counts: dict[str, dict[str, DecisionCounts]] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {"split": self.split, "samples": self.samples,
                "accuracy": {mode: {kind: c.to_json() for kind, c in kinds.items() if c.n}
                             for mode, kinds in self.counts.items()}}

    def markdown(self) -> str:
        """One row per decision kind, one accuracy column per mode (rates ×100)."""
        modes = list(self.counts)
        kinds = [k for k in KINDS if any(self.counts[m][k].n for m in modes)]
        lines = ["| decision | n | " + " | ".join(modes) + " | chance |",
                 "| --- | ---: | " + " | ".join("---:" for _ in modes) + " | ---: |"]
        for kind in kinds:
            first = self.counts[modes[0]][kind]
            cells = []
            for mode in modes:
                c = self.counts[mode][kind]
                cells.append(f"{100.0 * c.correct / c.n:.1f}" if c.n else "-")
            lines.append(f"| {kind} | {first.n} | " + " | ".join(cells) + f" | {100.0 * first.chance / first.n:.1f} |")
        return "\n".join(lines)


def room_lookup(data_dir: str | Path) -> dict[tuple[str, str], int] | None:
    """(scan, viewpoint) -> room index from a synthetic world's ``world.json``; None for other data."""
    from harness_adapters.synthetic.world import house_records

    try:
        houses = house_records(data_dir)
    except (FileNotFoundError, KeyError):  # not a synthetic world
        return None
    return {(scan, vp["image_id"]): int(vp["room"]) for scan, house in houses.items() for vp in house["viewpoints"]}


def _answer_log_probs(model: Any, batch: Any, blank: bool, no_distances: bool) -> list[float]:
    """Summed log-probability of each row's answer tokens after its prompt: the agent's answer
    scorer (``decoding.AnswerScorer``) on the model's device, pixels in the model's dtype."""
    import torch

    from tagavlm_plugin.decoding import AnswerScorer

    scorer = AnswerScorer(model)
    inputs = batch.model_inputs(scorer.device)
    inputs["pixel_values"] = inputs["pixel_values"].to(model.dtype)
    if blank:
        inputs["pixel_values"] = torch.zeros_like(inputs["pixel_values"])
    if no_distances:
        inputs["node_distances"] = torch.zeros_like(inputs["node_distances"])
    with torch.no_grad():
        return scorer.score_teacher_forced(inputs, batch.labels, batch.answer_width)


def check_modes(modes: Iterable[str]) -> list[str]:
    """``modes`` as a list; ValueError naming the unknown entries when it is empty or not a subset of
    :data:`MODES` (the CLI calls it before loading a checkpoint)."""
    modes = list(modes)
    unknown = [m for m in modes if m not in MODES]
    if unknown or not modes:
        raise ValueError(f"modes: {', '.join(unknown) or 'empty'} not in {', '.join(MODES)}")
    return modes


def probe_decisions(model: Any, tokenizer: Any, image_store: Any, sap_paths: Sequence[str | Path], split: str,
                    prompt_config: Any = None, max_samples: int = 300, modes: Iterable[str] = DEFAULT_MODES,
                    rooms: dict[tuple[str, str], int] | None = None, seed: int = 0,
                    rows_per_forward: int = 32, progress: bool = False) -> DecisionReport:
    """Accuracy of ``model`` on up to ``max_samples`` SAP samples drawn (seeded) from ``sap_paths``.

    ``progress``: a progress bar over the samples (stderr, shown only when it is a terminal), and
    progress lines on stdout when that is not a terminal (``tagavlm_plugin.progress``).
    """
    from tqdm.auto import tqdm

    from tagavlm_plugin.progress import ProgressLines
    from tagavlm_plugin.training.collator import SapCollator
    from tagavlm_plugin.training.dataset import GroundingExample, SapDataset

    modes = check_modes(modes)
    if max_samples < 1:
        raise ValueError(f"max_samples must be >= 1, got {max_samples}")
    model.eval()
    collator = SapCollator.for_model(tokenizer, model.config, image_store, max_length=1 << 20)
    dataset = SapDataset(list(sap_paths), prompt_config)
    try:
        order = list(range(len(dataset)))
        random.Random(seed).shuffle(order)
        chosen = order[:max_samples]
        report = DecisionReport(split=split, samples=len(chosen),
                                counts={m: {k: DecisionCounts() for k in KINDS} for m in modes})
        lines = ProgressLines("decisions", len(chosen), unit="sample", enabled=None if progress else False)
        for done, index in enumerate(tqdm(chosen, desc="decisions", unit="sample",
                                          disable=None if progress else True), start=1):
            example = dataset[index]
            prompt = example.prompt
            grounding = isinstance(example, GroundingExample)
            # a grounding sample is scored over its objects, a navigation one over stop (first) and the nodes
            targets = [obj.obj_id for obj in prompt.objects] if grounding else list(prompt.valid_targets.values())
            answers = [prompt.answer_text(t) for t in targets]
            label = answers.index(example.answer)
            variants = [dataclasses.replace(example, answer=a) for a in answers]
            bare = dataset.render(example.sample, instruction="") if "no_instruction" in modes else None
            kinds = ["object"] if grounding else ["stop"] if targets[label] is None else ["move"]
            if rooms is not None and not grounding and targets[label] is not None:
                here = rooms[(example.scan, example.sample.viewpoint)]
                there = rooms[(example.scan, targets[label])]
                kinds.append("move_cross_room" if here != there else "move_within_room")
            scores: dict[str, list[float]] = {mode: [] for mode in modes}
            for start in range(0, len(variants), rows_per_forward):
                rows = variants[start:start + rows_per_forward]
                # images loaded once for the modes that keep the instruction
                batch = collator(rows) if any(mode != "no_instruction" for mode in modes) else None
                for mode in modes:
                    if mode == "no_instruction":
                        bare_batch = collator([dataclasses.replace(bare, answer=row.answer) for row in rows])
                        scores[mode] += _answer_log_probs(model, bare_batch, False, False)
                    else:
                        scores[mode] += _answer_log_probs(model, batch, mode == "blank", mode == "no_distances")
            for mode in modes:
                best = max(range(len(answers)), key=lambda i: (scores[mode][i], -i))
                for kind in kinds:
                    report.counts[mode][kind].add(best == label, len(answers))
            lines.update(done)
        return report
    finally:
        dataset.close()


def probe_checkpoint(checkpoint: str | Path, data_dir: str | Path, split: str, image_store_config: Any,
                     prompt_config: Any = None, max_instructions: int | None = 150, max_samples: int = 300,
                     modes: Iterable[str] = DEFAULT_MODES, work_dir: str | Path | None = None, seed: int = 0,
                     progress: bool = False, device: str = "cpu", dtype: str = "float32") -> DecisionReport:
    """Build SAP samples of ``split`` of ``data_dir`` (first ``max_instructions``) into ``work_dir``
    (default: a temporary folder) and probe ``checkpoint`` on them (``progress``: a bar over them),
    with the model on ``device`` in ``dtype`` (``float32``, ``bfloat16``, ``float16``)."""
    import tempfile

    import torch

    from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, r2r_split_source
    from harness_adapters.camera_poses import open_image_store
    from tagavlm_plugin.agent import TORCH_DTYPES
    from tagavlm_plugin.checkpoints import load_tagavlm

    if dtype not in TORCH_DTYPES:
        raise ValueError(f"dtype: {dtype!r} is not one of {list(TORCH_DTYPES)}")
    # loaded in ``dtype`` (as the agent loads it: never a float32 copy first), then placed on ``device``
    model, tokenizer = load_tagavlm(Path(checkpoint), torch_dtype=TORCH_DTYPES[dtype], device=device)
    model = model.to(device=torch.device(device), dtype=TORCH_DTYPES[dtype])
    store = open_image_store(image_store_config)
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(work_dir) if work_dir is not None else Path(tmp) / "sap"
        build_sap(SapBuildConfig(sources=(r2r_split_source(Path(data_dir), split),), max_instructions=max_instructions),
                  folder)
        try:
            return probe_decisions(model, tokenizer, store, [folder], split, prompt_config, max_samples, modes,
                                   rooms=room_lookup(data_dir), seed=seed, progress=progress)
        finally:
            store.close()


__all__ = [
    "DEFAULT_MODES", "KINDS", "MODES", "DecisionCounts", "check_modes", "DecisionReport", "probe_checkpoint",
    "probe_decisions", "room_lookup",
]
