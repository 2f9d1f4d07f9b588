"""SAP samples as prompts and answers, and the deterministic order training reads them in.

:class:`SapDataset` rebuilds each sample's :class:`~tagavlm_plugin.topo_map.TopoMap` and renders
its prompt with :func:`~tagavlm_plugin.prompt.build_prompt` — the function the agent calls at
inference — so the training text is byte-identical to the evaluation text for the same map and
prompt config. The answer is :meth:`NavPrompt.answer_text` (``<node>i</node>`` or ``<stop>``
followed by ``<|im_end|>``). A grounding sample (REVERIE) becomes a :class:`GroundingExample`: the
prompt of :func:`~tagavlm_plugin.grounding.build_grounding_prompt` (what the agent's grounding step
builds) over the sample's object crops, and the answer :meth:`GroundingPrompt.answer_text` of the
target (``<obj>k</obj><|im_end|>``).

:class:`GlobalBatchPlan` fixes which samples form every optimizer step, independently of how many
processes share the step: the sample stream is a fresh permutation per epoch (seeded by
``seed + epoch``), step ``s`` takes the next ``effective_batch_size`` entries, and each
(micro-step, rank) pair takes a contiguous slice of them. Resuming at step ``s`` therefore reads
exactly the samples an uninterrupted run would have read, and a 2-process run sees the same
samples per step as a 1-process run with the same effective batch.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from ..grounding import GroundingConfig, GroundingPrompt, build_grounding_prompt
from ..prompt import NavPrompt, PromptConfig, build_prompt
from ..topo_map import TopoMap
from .samples import GroundingSample, Sample, SapSample, line_spans, parse_sample, sample_files


@dataclass(frozen=True)
class SapExample:
    """One sample rendered as text: the prompt (with its node images) and the answer."""

    prompt: NavPrompt
    answer: str
    """Target text, ending with ``<|im_end|>`` (the closing ChatML token is trained too)."""
    scan: str
    sample: SapSample

    @property
    def num_images(self) -> int:
        """Images of the prompt: one per map node."""
        return len(self.prompt.nodes)


@dataclass(frozen=True)
class GroundingExample:
    """One grounding sample rendered as text: the prompt over its object crops and the answer."""

    prompt: GroundingPrompt
    answer: str
    """``<obj>k</obj><|im_end|>`` naming the target."""
    scan: str
    sample: GroundingSample

    @property
    def num_images(self) -> int:
        """Images of the prompt: one crop per candidate object."""
        return len(self.prompt.objects)


Example = SapExample | GroundingExample
"""What :class:`SapDataset` yields."""


class SapDataset(torch.utils.data.Dataset):
    """Map-style dataset over one or more ``samples.jsonl`` files (concatenated in order).

    Lines are read on demand with ``os.pread`` (thread-safe, so loader threads can share it);
    the index holds two integers per sample. Navigation and grounding samples are indexed alike.
    """

    def __init__(self, paths: Sequence[str | os.PathLike], prompt_config: PromptConfig | None = None,
                 grounding_config: GroundingConfig | None = None) -> None:
        if not paths:
            raise ValueError("SapDataset: give at least one SAP sample folder or .jsonl file")
        self.prompt_config = prompt_config or PromptConfig()
        self.grounding_config = grounding_config or GroundingConfig()
        self.files: list[Path] = [sample_files(p) for p in paths]
        file_ids, offsets, lengths = [], [], []
        for i, file in enumerate(self.files):
            off, length = line_spans(file)
            if len(off) == 0:
                raise ValueError(f"SapDataset: {file} holds no samples")
            file_ids.append(np.full(len(off), i, dtype=np.int32))
            offsets.append(off)
            lengths.append(length)
        self._file_ids = np.concatenate(file_ids)
        self._offsets = np.concatenate(offsets)
        self._lengths = np.concatenate(lengths)
        self._fds: dict[int, int] = {}

    def __len__(self) -> int:
        return len(self._offsets)

    def _fd(self, file_id: int) -> int:
        fd = self._fds.get(file_id)
        if fd is None:
            fd = self._fds[file_id] = os.open(self.files[file_id], os.O_RDONLY)
        return fd

    def sample(self, index: int) -> Sample:
        """The raw sample ``index`` (IndexError outside ``0..len-1``)."""
        if not 0 <= index < len(self):
            raise IndexError(f"SapDataset index {index} outside 0..{len(self) - 1}")
        file_id = int(self._file_ids[index])
        raw = os.pread(self._fd(file_id), int(self._lengths[index]), int(self._offsets[index]))
        return parse_sample(raw.decode("utf-8"), f"{self.files[file_id]} (sample {index})")

    def __getitem__(self, index: int) -> Example:
        return self.render(self.sample(index))

    def render(self, sample: Sample, instruction: str | None = None) -> Example:
        """``sample`` as prompt and answer with this dataset's prompt config; ``instruction``, when
        given, replaces the sample's own (the map, node order and answer stay the same)."""
        text = sample.instruction if instruction is None else instruction
        if isinstance(sample, GroundingSample):
            # the agent's grounding step normalises the instruction as its navigation prompt does
            prompt = build_grounding_prompt(text, sample.crops(), self.grounding_config,
                                            normalise=self.prompt_config.normalise_instruction)
            return GroundingExample(prompt=prompt, answer=prompt.answer_text(sample.target_obj_id), scan=sample.scan,
                                    sample=sample)
        topo = TopoMap.from_dict(sample.graph)
        prompt = build_prompt(text, topo, self.prompt_config)
        if prompt.viewpoints != sample.node_order:
            raise ValueError(
                f"sample {sample.instr_id} step {sample.step}: the rebuilt map orders its nodes differently "
                "from the stored node_order (samples from another TopoMap version; rebuild them)"
            )
        return SapExample(prompt=prompt, answer=prompt.answer_text(sample.label_viewpoint), scan=sample.scan,
                          sample=sample)

    def close(self) -> None:
        for fd in self._fds.values():
            os.close(fd)
        self._fds.clear()

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_fds"] = {}  # file descriptors do not cross processes
        return state

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: os may already be gone
            pass


@dataclass(frozen=True)
class GlobalBatchPlan:
    """Which dataset indices every (optimizer step, micro-step, rank) reads; see the module docstring."""

    num_samples: int
    effective_batch_size: int
    per_device_batch_size: int
    world_size: int
    seed: int
    shuffle: bool = True

    def __post_init__(self) -> None:
        if self.num_samples < 1:
            raise ValueError("GlobalBatchPlan: the dataset is empty")
        chunk = self.per_device_batch_size * self.world_size
        if self.effective_batch_size % chunk:
            raise ValueError(
                f"GlobalBatchPlan: effective batch {self.effective_batch_size} is not a multiple of "
                f"per-device batch {self.per_device_batch_size} x world size {self.world_size}"
            )

    @property
    def accumulation_steps(self) -> int:
        return self.effective_batch_size // (self.per_device_batch_size * self.world_size)

    def _permutation(self, epoch: int) -> np.ndarray:
        if not self.shuffle:
            return np.arange(self.num_samples)
        rng = np.random.default_rng([self.seed, epoch])
        return rng.permutation(self.num_samples)

    def stream(self, start: int, count: int) -> list[int]:
        """Entries ``start .. start+count-1`` of the endless epoch-by-epoch sample stream."""
        out: list[int] = []
        pos = start
        perm_epoch, perm = -1, None
        while len(out) < count:
            epoch, offset = divmod(pos, self.num_samples)
            if epoch != perm_epoch:
                perm_epoch, perm = epoch, self._permutation(epoch)
            take = min(count - len(out), self.num_samples - offset)
            out.extend(int(i) for i in perm[offset:offset + take])
            pos += take
        return out

    def step_indices(self, step: int) -> list[int]:
        """All indices of optimizer step ``step`` (0-based), in micro-step-major, rank-minor order."""
        return self.stream(step * self.effective_batch_size, self.effective_batch_size)

    def micro_batches(self, step: int, rank: int) -> list[list[int]]:
        """The ``accumulation_steps`` micro-batches process ``rank`` computes in step ``step``."""
        if not 0 <= rank < self.world_size:
            raise ValueError(f"rank {rank} outside 0..{self.world_size - 1}")
        indices = self.step_indices(step)
        pd = self.per_device_batch_size
        chunk = pd * self.world_size
        return [indices[m * chunk + rank * pd: m * chunk + (rank + 1) * pd] for m in range(self.accumulation_steps)]

    def epoch_of(self, step: int) -> float:
        """Fractional epoch reached after ``step`` optimizer steps."""
        return step * self.effective_batch_size / self.num_samples
