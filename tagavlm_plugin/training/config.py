"""Typed configuration of the SAP training recipe (``tagavlm train --config FILE``).

Each section maps onto one block of ``eval_configs/train_*.yaml``; unknown keys and impossible
values fail in :func:`tagavlm_plugin.config_utils.load_config` with the dotted field name
(``optim.lr``, ``batch.per_device_batch_size``). Checks that need the launch environment (the world
size, whether bf16 is available) run in :meth:`TrainConfig.resolve_accumulation` and the recipe's
``setup`` phase, and name the fields too.

    cfg = load_config(TrainConfig, "eval_configs/train_stage2_r2r.yaml", ["optim.lr=2e-5"])
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..config_utils import ConfigError
from ..grounding import GroundingConfig
from ..image_stores import ImageStoreConfig
from ..prompt import PromptConfig

TRAINABLE_PARTS = ("vision_tower", "projector", "image_newline", "llm", "star")
"""Parameter groups that ``model.trainable`` may name (see ``recipe.PART_OF_PARAMETER``)."""

DEFAULT_TRAINABLE = ("projector", "image_newline", "llm", "star")
"""The paper's full fine-tune: everything except the SigLIP vision tower."""

Strategy = Literal["auto", "single", "ddp", "fsdp", "deepspeed_zero2"]
MixedPrecision = Literal["auto", "bf16", "fp16", "no"]


@dataclass
class ModelSection:
    """Which weights training starts from and which of them it updates."""

    init_from: Path | None = None
    """Checkpoint in our HF format (``save_pretrained`` output, e.g. a converted LLaVA-OneVision base
    or the stage-1 result). Exactly one of ``init_from`` / ``preset`` must be set."""
    preset: str | None = None
    """Name of a randomly initialised architecture from ``tagavlm_plugin.presets`` (tests, demos)."""
    preset_overrides: dict[str, Any] = field(default_factory=dict)
    """Config fields changed on top of ``preset`` (e.g. ``{num_hidden_layers: 2}``)."""
    checkpoint_overrides: dict[str, Any] = field(default_factory=dict)
    """``TagaVLMConfig`` fields changed on top of ``init_from``'s ``config.json`` (e.g.
    ``{star_enabled: false}`` trains the no-STAR ablation from a checkpoint that has STAR weights)."""
    tokenizer: Path | None = None
    """Tokenizer folder; defaults to the one saved next to ``init_from`` (required with ``preset``)."""
    trainable: list[str] = field(default_factory=lambda: list(DEFAULT_TRAINABLE))
    """Parts updated by the optimizer; the rest are frozen (``requires_grad=False``)."""
    gradient_checkpointing: bool = False
    """Recompute decoder activations in the backward pass (saves memory, costs ~30% time)."""

    def __post_init__(self) -> None:
        if (self.init_from is None) == (self.preset is None):
            raise ConfigError("model: set exactly one of model.init_from (a checkpoint) or model.preset")
        if self.preset_overrides and self.preset is None:
            raise ConfigError("model.preset_overrides: only allowed together with model.preset")
        if self.checkpoint_overrides and self.init_from is None:
            raise ConfigError("model.checkpoint_overrides: only allowed together with model.init_from")
        unknown = [p for p in self.trainable if p not in TRAINABLE_PARTS]
        if unknown:
            raise ConfigError(
                f"model.trainable: unknown part {unknown[0]!r} (choose from {', '.join(TRAINABLE_PARTS)})"
            )
        if not self.trainable:
            raise ConfigError("model.trainable: must name at least one part")
        if len(set(self.trainable)) != len(self.trainable):
            raise ConfigError(f"model.trainable: duplicate entries in {self.trainable}")


@dataclass
class DataSection:
    """The SAP samples (``tagavlm build-sap`` outputs) and how they become model inputs."""

    train: list[Path] = field(default_factory=list)
    """SAP sample folders (each with ``manifest.json`` and ``samples.jsonl``) or ``.jsonl`` files;
    concatenated in the given order before shuffling. Navigation and grounding samples (REVERIE
    builds) train alike: the same loss on the answer tokens."""
    image_store: ImageStoreConfig = field(default_factory=ImageStoreConfig)
    """Where node images come from (same section as the evaluation configs)."""
    prompt: PromptConfig = field(default_factory=PromptConfig)
    """Prompt variant; must match the one used at evaluation (the prompt builder is shared)."""
    grounding: GroundingConfig = field(default_factory=GroundingConfig)
    """The grounding prompt of grounding samples (``build-sap --dataset reverie``); must match the
    agent's at evaluation (``tagavlm_plugin.grounding``)."""
    max_length: int = 16384
    """Longest tokenised sample (visual tokens included); a longer sample is an error, not a silent
    truncation, since cutting the answer away would train on nothing."""
    shuffle: bool = True
    """Reshuffle the samples every epoch with ``seed + epoch``."""
    num_workers: int = 0
    """Background threads that load images and tokenise the next micro-batches."""

    def __post_init__(self) -> None:
        if self.max_length < 1:
            raise ConfigError(f"data.max_length: must be >= 1, got {self.max_length}")
        if self.num_workers < 0:
            raise ConfigError(f"data.num_workers: must be >= 0, got {self.num_workers}")


@dataclass
class OptimSection:
    """AdamW with linear warm-up and cosine decay (the paper: Adam, lr 1e-5)."""

    lr: float = 1e-5
    """Peak learning rate."""
    weight_decay: float = 0.0
    """Decoupled weight decay (biases, norms and STAR parameters are never decayed)."""
    betas: tuple[float, float] = (0.9, 0.999)
    """AdamW betas."""
    eps: float = 1e-8
    """AdamW epsilon."""
    warmup_ratio: float = 0.03
    """Fraction of ``max_steps`` spent warming up linearly from 0 (LLaVA's default)."""
    schedule: Literal["cosine", "linear", "constant"] = "cosine"
    """Shape of the decay after warm-up."""
    min_lr_ratio: float = 0.0
    """Final learning rate as a fraction of ``lr``."""
    max_grad_norm: float | None = 1.0
    """Clip the global gradient norm; ``null`` disables clipping."""

    def __post_init__(self) -> None:
        if not self.lr > 0:
            raise ConfigError(f"optim.lr: must be > 0, got {self.lr}")
        if self.weight_decay < 0:
            raise ConfigError(f"optim.weight_decay: must be >= 0, got {self.weight_decay}")
        if not all(0.0 <= b < 1.0 for b in self.betas):
            raise ConfigError(f"optim.betas: each must be in [0, 1), got {list(self.betas)}")
        if not self.eps > 0:
            raise ConfigError(f"optim.eps: must be > 0, got {self.eps}")
        if not 0.0 <= self.warmup_ratio < 1.0:
            raise ConfigError(f"optim.warmup_ratio: must be in [0, 1), got {self.warmup_ratio}")
        if not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ConfigError(f"optim.min_lr_ratio: must be in [0, 1], got {self.min_lr_ratio}")
        if self.max_grad_norm is not None and not self.max_grad_norm > 0:
            raise ConfigError(f"optim.max_grad_norm: must be > 0 or null, got {self.max_grad_norm}")


@dataclass
class BatchSection:
    """Effective batch = per-device batch × gradient accumulation × world size."""

    effective_batch_size: int = 16
    """Samples per optimizer step over all processes (the paper: 16)."""
    per_device_batch_size: int = 1
    """Samples per forward pass on one process."""
    gradient_accumulation_steps: int | None = None
    """Micro-batches per optimizer step; ``null`` derives it from the other two and the world size."""

    def __post_init__(self) -> None:
        if self.effective_batch_size < 1:
            raise ConfigError(f"batch.effective_batch_size: must be >= 1, got {self.effective_batch_size}")
        if self.per_device_batch_size < 1:
            raise ConfigError(f"batch.per_device_batch_size: must be >= 1, got {self.per_device_batch_size}")
        if self.gradient_accumulation_steps is not None and self.gradient_accumulation_steps < 1:
            raise ConfigError(
                f"batch.gradient_accumulation_steps: must be >= 1 or null, got {self.gradient_accumulation_steps}"
            )


@dataclass
class DistributedSection:
    """The engine that spreads training over processes (always through ``accelerate``)."""

    strategy: Strategy = "auto"
    """``auto``: what the launcher configured (``accelerate launch --config_file``), else DDP when
    several processes run and a plain single process otherwise. ``fsdp`` shards parameters,
    gradients and optimizer state (full shard, one unit per decoder layer); ``deepspeed_zero2``
    shards gradients and optimizer state (needs the ``deepspeed`` package)."""
    mixed_precision: MixedPrecision = "auto"
    """``auto``: bf16 where the device supports it, else full precision."""
    fsdp_cpu_offload: bool = False
    """FSDP only: keep sharded parameters on the CPU between uses."""
    zero_offload_optimizer: bool = False
    """ZeRO-2 only: keep the optimizer state in CPU memory."""
    find_unused_parameters: bool = False
    """DDP only: needed when some trainable parameter gets no gradient in a step."""

    def __post_init__(self) -> None:
        if self.fsdp_cpu_offload and self.strategy not in ("fsdp", "auto"):
            raise ConfigError(f"distributed.fsdp_cpu_offload: only with strategy fsdp, got {self.strategy!r}")
        if self.zero_offload_optimizer and self.strategy not in ("deepspeed_zero2", "auto"):
            raise ConfigError(
                f"distributed.zero_offload_optimizer: only with strategy deepspeed_zero2, got {self.strategy!r}"
            )


@dataclass
class CheckpointSection:
    """Where the run writes, how often it checkpoints, and how it resumes."""

    output_dir: Path = Path("runs/train")
    """Run folder: ``config.yaml``, ``metrics.jsonl``, ``checkpoints/step_XXXXXXX/`` and ``final/``."""
    save_every_steps: int = 500
    """Optimizer steps between checkpoints (0: only the final one)."""
    keep_last: int = 2
    """Checkpoints kept (older ones are deleted after a newer one is complete); 0 keeps all."""
    resume: Literal["auto", "never"] = "auto"
    """``auto``: continue from the newest complete checkpoint in ``output_dir`` if there is one."""

    def __post_init__(self) -> None:
        if self.save_every_steps < 0:
            raise ConfigError(f"checkpoint.save_every_steps: must be >= 0, got {self.save_every_steps}")
        if self.keep_last < 0:
            raise ConfigError(f"checkpoint.keep_last: must be >= 0, got {self.keep_last}")


@dataclass
class LoggingSection:
    """Progress bar and the JSON-lines metrics log."""

    log_every_steps: int = 10
    """Optimizer steps between ``metrics.jsonl`` records (loss and rates averaged over them)."""
    progress_bar: bool = True
    """A tqdm bar on the main process."""

    def __post_init__(self) -> None:
        if self.log_every_steps < 1:
            raise ConfigError(f"logging.log_every_steps: must be >= 1, got {self.log_every_steps}")


@dataclass
class ValidationSection:
    """Optional periodic navigation evaluation (the callback is supplied by the CLI layer)."""

    every_steps: int = 0
    """Optimizer steps between validations; 0 disables it."""
    split: str = "val_unseen"
    """Built-in harness split to evaluate."""
    max_episodes: int | None = 200
    """Evaluate this many episodes of the split (``null``: all), the first ones in file order."""
    data_dir: Path | None = None
    """Folder with ``r2r/`` and ``connectivity/``; defaults to the training data's ``--data-dir``."""

    def __post_init__(self) -> None:
        if self.every_steps < 0:
            raise ConfigError(f"validation.every_steps: must be >= 0, got {self.every_steps}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ConfigError(f"validation.max_episodes: must be >= 1 or null, got {self.max_episodes}")


@dataclass
class TrainConfig:
    """One SAP training stage (the paper has two: see ``eval_configs/train_stage*.yaml``)."""

    max_steps: int = 5000
    """Optimizer steps of the stage (stage 1: 12,500; stage 2: 5,000)."""
    seed: int = 0
    """Seeds model init (presets), data order and dropout; every process derives its streams from it."""
    model: ModelSection = field(default_factory=lambda: ModelSection(preset="tiny"))
    data: DataSection = field(default_factory=DataSection)
    optim: OptimSection = field(default_factory=OptimSection)
    batch: BatchSection = field(default_factory=BatchSection)
    distributed: DistributedSection = field(default_factory=DistributedSection)
    checkpoint: CheckpointSection = field(default_factory=CheckpointSection)
    logging: LoggingSection = field(default_factory=LoggingSection)
    validation: ValidationSection = field(default_factory=ValidationSection)

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ConfigError(f"max_steps: must be >= 1, got {self.max_steps}")
        if not self.data.train:
            raise ConfigError("data.train: list at least one SAP sample folder or .jsonl file")

    @property
    def warmup_steps(self) -> int:
        """Warm-up length in optimizer steps."""
        return int(self.optim.warmup_ratio * self.max_steps)

    def resolve_accumulation(self, world_size: int) -> int:
        """Gradient accumulation steps for ``world_size`` processes; raises naming ``batch.*``.

        The product per-device × accumulation × world must equal the effective batch exactly,
        because the paper's optimisation (lr 1e-5 at batch 16) is tuned for that batch.
        """
        b = self.batch
        per_step = b.per_device_batch_size * world_size
        if b.gradient_accumulation_steps is None:
            if b.effective_batch_size % per_step:
                raise ConfigError(
                    f"batch.effective_batch_size: {b.effective_batch_size} is not divisible by "
                    f"batch.per_device_batch_size ({b.per_device_batch_size}) x world size ({world_size})"
                )
            return b.effective_batch_size // per_step
        if per_step * b.gradient_accumulation_steps != b.effective_batch_size:
            raise ConfigError(
                f"batch.gradient_accumulation_steps: per_device_batch_size {b.per_device_batch_size} x "
                f"gradient_accumulation_steps {b.gradient_accumulation_steps} x world size {world_size} = "
                f"{per_step * b.gradient_accumulation_steps}, "
                f"but batch.effective_batch_size is {b.effective_batch_size}"
            )
        return b.gradient_accumulation_steps
