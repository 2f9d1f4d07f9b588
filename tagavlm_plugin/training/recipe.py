"""The SAP training recipe: ``setup`` → ``train`` → ``save_checkpoint`` → ``cleanup``.

    tagavlm train --config eval_configs/train_stage2_r2r.yaml
    accelerate launch --config_file eval_configs/accelerate_fsdp.yaml -m harness_adapters.cli train --config ...
    torchrun --nproc_per_node 8 -m harness_adapters.cli train --config ... --set distributed.strategy=ddp

A torchtune-style recipe (fixed phases, no inheritance) on top of ``accelerate``: the engine
(single process, DDP, FSDP, DeepSpeed ZeRO-2) comes from the config or the launcher; the recipe
owns only what is specific to SAP:

* **Loss.** Cross-entropy on the answer tokens and the closing ``<|im_end|>`` (a node or stop of a
  navigation sample, an ``<obj>k</obj>`` of a grounding sample: both kinds alike), normalised by the
  number of supervised tokens of the *whole effective batch* (all micro-batches, all processes).
  Each process scales its summed loss by ``world × accumulation / global_tokens``; accelerate
  divides by the accumulation steps and DDP/FSDP/ZeRO average over processes, so the gradient is
  that of one big batch, whatever the split — which is what makes a 2-process run equal a
  1-process run with the same effective batch. Logits are computed only for the last
  ``answer_width + 1`` positions (rows are left-padded, answers end every row).
* **Data order.** :class:`~tagavlm_plugin.training.dataset.GlobalBatchPlan`: step ``s`` reads the
  same samples however many processes run, and resuming at ``s`` continues the stream exactly.
* **Checkpoints.** ``checkpoints/step_XXXXXXX/`` holds ``state/`` (accelerate's model, optimizer,
  scheduler and per-process RNG states), ``model/`` (our HF format: ``save_pretrained`` +
  tokenizer, loadable by the agent) and ``trainer_state.json`` (step, samples and tokens seen).
  A checkpoint is written to ``*.tmp`` and renamed when complete, so a kill mid-save leaves the
  previous one intact; ``resume: auto`` continues from the newest complete one.
"""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable

import torch
import torch.nn.functional as F

from ..config_utils import ConfigError, to_dict
from ..errors import missing_path_message
from ..image_stores import STORE_PATH_FIELDS, ImageStore, open_image_store
from ..modeling import IGNORE_INDEX, TagaVLMForConditionalGeneration
from ..progress import ProgressLines, is_terminal
from .collator import SapBatch, SapCollator
from .config import TrainConfig
from .dataset import GlobalBatchPlan, SapDataset

ValidationCallback = Callable[[TagaVLMForConditionalGeneration, Any, int], dict[str, float]]
"""``(unwrapped model, tokenizer, step) -> metrics``; runs on the main process only."""

CHECKPOINTS_DIRNAME = "checkpoints"
CHECKPOINT_PREFIX = "step_"
CHECKPOINT_DIGITS = 7
TMP_SUFFIX = ".tmp"
STATE_DIRNAME = "state"
MODEL_DIRNAME = "model"
FINAL_DIRNAME = "final"
TRAINER_STATE_FILENAME = "trainer_state.json"
METRICS_FILENAME = "metrics.jsonl"
CONFIG_FILENAME = "config.yaml"

STAR_BIAS_SUFFIX = ".star_proj.bias"
"""STAR's ``Linear(1, H)`` bias adds the same constant to every score of a row, so softmax cancels
it: it can never receive a gradient. It is always frozen (DDP would otherwise fail on a parameter
without gradient, and AdamW would carry state for nothing)."""

NO_DECAY_PARTS = ("star", "image_newline")
"""Parts whose parameters are never weight-decayed (besides every bias and norm weight)."""


# --------------------------------------------------------------------------- parameter groups
def parameter_part(name: str) -> str:
    """The ``model.trainable`` part a parameter belongs to; ValueError for an unknown name."""
    if ".star_proj." in name:
        return "star"
    if name.startswith("model.vision_tower."):
        return "vision_tower"
    if name.startswith("model.multi_modal_projector."):
        return "projector"
    if name == "model.image_newline":
        return "image_newline"
    if name.startswith(("model.language_model.", "lm_head.")):
        return "llm"
    raise ValueError(f"parameter {name!r} belongs to no known part (vision_tower, projector, image_newline, llm, star)")


def apply_trainable(model: torch.nn.Module, parts: Iterable[str]) -> dict[str, int]:
    """Freeze everything outside ``parts`` (and STAR's softmax-invariant bias); returns trainable
    parameter counts per part."""
    parts = set(parts)
    counts: dict[str, int] = {}
    for name, param in model.named_parameters():
        part = parameter_part(name)
        trainable = part in parts and not name.endswith(STAR_BIAS_SUFFIX)
        param.requires_grad_(trainable)
        if trainable:
            counts[part] = counts.get(part, 0) + param.numel()
    missing = parts - set(counts)
    if missing:
        raise ConfigError(f"model.trainable: the model has no parameters for {sorted(missing)}")
    return counts


def optimizer_groups(model: torch.nn.Module, weight_decay: float) -> list[dict]:
    """AdamW groups: decayed matrices, and undecayed biases / norms / STAR / image_newline."""
    decay, no_decay = [], []
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if param.ndim < 2 or name.endswith(".bias") or parameter_part(name) in NO_DECAY_PARTS:
            no_decay.append(param)
        else:
            decay.append(param)
    groups = [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return [g for g in groups if g["params"]]


def lr_multiplier(step: int, warmup_steps: int, total_steps: int, schedule: str, min_ratio: float) -> float:
    """LR factor for optimizer step ``step`` (0-based): linear warm-up, then cosine/linear/constant."""
    if warmup_steps > 0 and step < warmup_steps:
        return (step + 1) / warmup_steps
    if schedule == "constant":
        return 1.0
    decay_steps = max(1, total_steps - warmup_steps)
    progress = min(1.0, (step - warmup_steps) / decay_steps)
    if schedule == "cosine":
        shape = 0.5 * (1.0 + math.cos(math.pi * progress))
    elif schedule == "linear":
        shape = 1.0 - progress
    else:
        raise ValueError(f"optim.schedule: unknown schedule {schedule!r}")
    return min_ratio + (1.0 - min_ratio) * shape


def answer_loss_sum(logits: torch.Tensor, labels: torch.Tensor, answer_width: int) -> torch.Tensor:
    """Summed cross-entropy of the last ``answer_width`` label positions.

    logits (B, answer_width + 1, V): the model's last positions (``logits_to_keep``); position j
    predicts token j + 1. labels (B, L): ``IGNORE_INDEX`` outside the answers.
    """
    predictions = logits[:, :-1, :].float()  # (B, W, V)
    targets = labels[:, -answer_width:]  # (B, W)
    return F.cross_entropy(predictions.reshape(-1, predictions.shape[-1]), targets.reshape(-1),
                           ignore_index=IGNORE_INDEX, reduction="sum")


# --------------------------------------------------------------------------- trainer state
@dataclass
class TrainerState:
    """Progress counters saved with every checkpoint (the data position is ``step``)."""

    step: int = 0
    """Optimizer steps completed."""
    samples_seen: int = 0
    tokens_seen: int = 0
    """Supervised (answer) tokens seen."""
    data_order: dict | None = None
    """What fixes the sample order (dataset size, effective batch, seed, shuffle): a resume with
    other values would not continue the same stream, so it is refused."""

    def to_json(self) -> dict:
        return {"step": self.step, "samples_seen": self.samples_seen, "tokens_seen": self.tokens_seen,
                "data_order": self.data_order}


def checkpoint_dirs(output_dir: Path) -> list[Path]:
    """Complete checkpoints of a run folder, oldest first."""
    root = output_dir / CHECKPOINTS_DIRNAME
    if not root.is_dir():
        return []
    found = [p for p in root.iterdir() if p.is_dir() and p.name.startswith(CHECKPOINT_PREFIX)
             and not p.name.endswith(TMP_SUFFIX) and (p / TRAINER_STATE_FILENAME).is_file()]
    return sorted(found, key=lambda p: int(p.name[len(CHECKPOINT_PREFIX):]))


INIT_FROM_HINT = ("a checkpoint folder in our format: `tagavlm convert SRC DST` writes one from a released or "
                  "base checkpoint (stage 1), a stage-1 run writes its final/ (stage 2)")


def check_train_inputs(cfg: TrainConfig) -> None:
    """Refuse, naming the config field, an input the run would read that does not exist: the base
    checkpoint, the tokenizer, the SAP samples, the image store's files. ``setup()`` calls it first; the
    CLI calls it right after locking ``checkpoint.output_dir``, before any data is read, and releases
    the folder (removing it if it made it) when it fails."""
    m = cfg.model
    if m.init_from is not None:
        if not Path(m.init_from).is_dir():
            raise ConfigError(missing_path_message("model.init_from", m.init_from, "folder not found", INIT_FROM_HINT))
        if not (Path(m.init_from) / "config.json").is_file():
            raise ConfigError(missing_path_message("model.init_from", m.init_from, "no checkpoint (config.json) in",
                                                   INIT_FROM_HINT))
    if m.tokenizer is not None and not Path(m.tokenizer).is_dir():
        raise ConfigError(missing_path_message("model.tokenizer", m.tokenizer, "folder not found"))
    for i, path in enumerate(cfg.data.train):
        if not Path(path).exists():
            raise ConfigError(missing_path_message(f"data.train[{i}]", path, "SAP samples not found",
                                                   "build them with `tagavlm build-sap`"))
    store = cfg.data.image_store
    for name in STORE_PATH_FIELDS:
        path = getattr(store, name, None)
        if path is not None and not Path(path).exists():
            raise ConfigError(missing_path_message(f"data.image_store.{name}", path, "not found"))


def _cpu_only() -> bool:
    """No accelerator device: accelerate must then be told to run (and distribute, with gloo) on CPU."""
    return not torch.accelerator.is_available()


def _resolve_mixed_precision(choice: str) -> str:
    if choice != "auto":
        return choice
    if torch.cuda.is_available() and torch.cuda.is_bf16_supported():
        return "bf16"
    return "no"


# --------------------------------------------------------------------------- the recipe
class SapRecipe:
    """One training stage. Call :meth:`setup`, :meth:`train`, then :meth:`cleanup` (always)."""

    def __init__(self, config: TrainConfig, validate: ValidationCallback | None = None,
                 image_store: ImageStore | None = None) -> None:
        self.config = config
        self.validate = validate
        self._image_store = image_store
        self.state = TrainerState()
        self.accelerator = None
        self._executor: ThreadPoolExecutor | None = None
        self._metrics_file = None

    # ------------------------------------------------------------------ setup
    def _build_accelerator(self, world_size: int, accumulation: int):
        from accelerate import Accelerator
        from accelerate.utils import DistributedDataParallelKwargs

        dist = self.config.distributed
        strategy = dist.strategy
        kwargs: dict[str, Any] = {
            "cpu": _cpu_only(),
            "mixed_precision": _resolve_mixed_precision(dist.mixed_precision),
            "gradient_accumulation_steps": accumulation,
            # The recipe steps the scheduler once per optimizer step itself; accelerate's default
            # would step it once per process and step.
            "step_scheduler_with_optimizer": False,
            "kwargs_handlers": [DistributedDataParallelKwargs(find_unused_parameters=dist.find_unused_parameters)],
        }
        if strategy == "single" and world_size > 1:
            raise ConfigError(f"distributed.strategy: 'single' but {world_size} processes were launched")
        if strategy == "fsdp":
            from accelerate.utils import FullyShardedDataParallelPlugin

            kwargs["fsdp_plugin"] = FullyShardedDataParallelPlugin(
                fsdp_version=2,
                auto_wrap_policy="transformer_based_wrap",
                transformer_cls_names_to_wrap=list(TagaVLMForConditionalGeneration._no_split_modules),
                reshard_after_forward=True,
                cpu_offload=dist.fsdp_cpu_offload,
                state_dict_type="SHARDED_STATE_DICT",
                activation_checkpointing=False,  # model.gradient_checkpointing is applied by the model
            )
        elif strategy == "deepspeed_zero2":
            try:
                import deepspeed  # noqa: F401  (accelerate drives it; we only check it is there)
            except ImportError:
                raise ConfigError(
                    "distributed.strategy: deepspeed_zero2 needs the deepspeed package "
                    "(pip install deepspeed); or use strategy fsdp"
                ) from None
            from accelerate.utils import DeepSpeedPlugin

            kwargs["deepspeed_plugin"] = DeepSpeedPlugin(
                zero_stage=2,
                gradient_accumulation_steps=accumulation,
                gradient_clipping=self.config.optim.max_grad_norm or 0.0,
                offload_optimizer_device="cpu" if dist.zero_offload_optimizer else "none",
            )
        accelerator = Accelerator(**kwargs)
        wanted = {"fsdp": "FSDP", "deepspeed_zero2": "DEEPSPEED"}.get(strategy)
        got = str(accelerator.distributed_type).rsplit(".", 1)[-1]
        if wanted is not None and got != wanted:
            # accelerate silently falls back to DDP where the engine is unavailable (e.g. FSDP on CPU)
            raise ConfigError(
                f"distributed.strategy: {strategy} was asked for but accelerate runs {got} "
                "(FSDP and DeepSpeed need accelerator devices and a distributed launch: torchrun or accelerate launch)"
            )
        return accelerator

    def _load_tokenizer(self):
        from transformers import AutoTokenizer

        m = self.config.model
        path = m.tokenizer or m.init_from
        if path is None:
            raise ConfigError(
                "model.tokenizer: required with model.preset (a folder written by tokenizer.save_pretrained)"
            )
        if not Path(path).is_dir():
            field = "model.tokenizer" if m.tokenizer is not None else "model.init_from"
            raise ConfigError(f"{field}: folder not found: {path}")
        return AutoTokenizer.from_pretrained(str(path))

    def _build_model(self, tokenizer) -> TagaVLMForConditionalGeneration:
        m = self.config.model
        if m.preset is not None:
            from .. import presets
            from ..tokenization import image_token_id

            if m.preset != "tiny":
                raise ConfigError(f"model.preset: unknown preset {m.preset!r} (known: tiny)")
            overrides = dict(m.preset_overrides)
            text = {"vocab_size": len(tokenizer), **overrides.pop("text", {})}
            overrides.setdefault("image_token_id", image_token_id(tokenizer))
            try:
                model_config = presets.tiny_config(text=text, **overrides)
            except (TypeError, ValueError) as exc:
                raise ConfigError(f"model.preset_overrides: {exc}") from None
            return TagaVLMForConditionalGeneration(model_config)
        if not (Path(m.init_from) / "config.json").is_file():
            raise ConfigError(f"model.init_from: no checkpoint (config.json) in {m.init_from}")
        from ..configuration import TagaVLMConfig

        model_config = TagaVLMConfig.from_pretrained(str(m.init_from))
        for key, value in m.checkpoint_overrides.items():
            if not hasattr(model_config, key):
                raise ConfigError(f"model.checkpoint_overrides.{key}: not a TagaVLMConfig field")
            setattr(model_config, key, value)
        try:
            model_config._validate_tagavlm_fields()
        except ValueError as exc:
            raise ConfigError(f"model.checkpoint_overrides: {exc}") from None
        # Master weights in float32 whatever the checkpoint stores; mixed precision is autocast.
        return TagaVLMForConditionalGeneration.from_pretrained(str(m.init_from), config=model_config,
                                                               dtype=torch.float32)

    def setup(self) -> None:
        """Build engine, model, optimizer, schedule and data; resume from the newest checkpoint."""
        from accelerate import PartialState
        from accelerate.utils import set_seed

        cfg = self.config
        check_train_inputs(cfg)
        world_size = PartialState(cpu=_cpu_only()).num_processes
        accumulation = cfg.resolve_accumulation(world_size)
        if cfg.validation.every_steps and cfg.distributed.strategy == "fsdp":
            raise ConfigError("validation.every_steps: inline validation needs whole weights on one process; "
                              "with strategy fsdp evaluate saved checkpoints with `tagavlm eval` instead")
        self.accelerator = acc = self._build_accelerator(world_size, accumulation)
        self.output_dir = Path(cfg.checkpoint.output_dir)
        set_seed(cfg.seed)

        self.tokenizer = self._load_tokenizer()
        model = self._build_model(self.tokenizer)
        self.trainable_counts = apply_trainable(model, cfg.model.trainable)
        if cfg.model.gradient_checkpointing:
            model.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
            model.config.use_cache = False
        o = cfg.optim
        optimizer = torch.optim.AdamW(optimizer_groups(model, o.weight_decay), lr=o.lr, betas=tuple(o.betas), eps=o.eps)
        warmup = cfg.warmup_steps
        scheduler = torch.optim.lr_scheduler.LambdaLR(
            optimizer, lambda step: lr_multiplier(step, warmup, cfg.max_steps, o.schedule, o.min_lr_ratio))
        self.model, self.optimizer, self.scheduler = acc.prepare(model, optimizer, scheduler)
        self.model_config = model.config

        self.dataset = SapDataset(cfg.data.train, cfg.data.prompt, cfg.data.grounding)
        self.plan = GlobalBatchPlan(
            num_samples=len(self.dataset),
            effective_batch_size=cfg.batch.effective_batch_size,
            per_device_batch_size=cfg.batch.per_device_batch_size,
            world_size=world_size,
            seed=cfg.seed,
            shuffle=cfg.data.shuffle,
        )
        store = self._image_store if self._image_store is not None else open_image_store(cfg.data.image_store)
        self.collator = SapCollator.for_model(self.tokenizer, self.model_config, store, cfg.data.max_length)
        if cfg.data.num_workers > 0:
            self._executor = ThreadPoolExecutor(max_workers=cfg.data.num_workers, thread_name_prefix="sap-collate")

        if acc.is_main_process:
            self.output_dir.mkdir(parents=True, exist_ok=True)
            for stale in (self.output_dir / CHECKPOINTS_DIRNAME).glob(f"*{TMP_SUFFIX}"):
                shutil.rmtree(stale)  # a save that was killed half-way
            import yaml

            (self.output_dir / CONFIG_FILENAME).write_text(yaml.safe_dump(to_dict(cfg), sort_keys=False))
        acc.wait_for_everyone()
        self.state.data_order = self._data_order()
        found = checkpoint_dirs(self.output_dir)
        if found and cfg.checkpoint.resume == "never":
            raise ConfigError(f"checkpoint.resume: never, but {self.output_dir} already holds checkpoints "
                              f"(newest {found[-1].name}); use a new checkpoint.output_dir or resume: auto")
        if found:
            self._load_checkpoint(found[-1])
        self._open_metrics()

    def _load_checkpoint(self, folder: Path) -> None:
        self.accelerator.load_state(str(folder / STATE_DIRNAME))
        data = json.loads((folder / TRAINER_STATE_FILENAME).read_text())
        saved = TrainerState(**data)
        current = self._data_order()
        if saved.data_order is not None and saved.data_order != current:
            changed = sorted(k for k in current if saved.data_order.get(k) != current[k])
            raise ConfigError(
                f"checkpoint.resume: {folder} was trained with another data order ({', '.join(changed)}: "
                f"{ {k: saved.data_order.get(k) for k in changed} } -> { {k: current[k] for k in changed} }); "
                "resume with the same data and batch settings, or set checkpoint.resume=never with a new output_dir"
            )
        saved.data_order = current
        self.state = saved
        self.accelerator.print(f"resumed from {folder} at step {self.state.step}")

    def _data_order(self) -> dict:
        p = self.plan
        return {"num_samples": p.num_samples, "effective_batch_size": p.effective_batch_size, "seed": p.seed,
                "shuffle": p.shuffle}

    def _open_metrics(self) -> None:
        """Open ``metrics.jsonl`` for appending, first dropping records past the resumed step."""
        if not self.accelerator.is_main_process:
            return
        path = self.output_dir / METRICS_FILENAME
        kept = []
        if path.exists():
            for line in path.read_text().splitlines():
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by a kill
                if record.get("step", 0) <= self.state.step:
                    kept.append(line)
        path.write_text("".join(line + "\n" for line in kept))
        self._metrics_file = open(path, "a", encoding="utf-8")

    # ------------------------------------------------------------------ train
    def _collate(self, indices: list[int]) -> SapBatch:
        return self.collator([self.dataset[i] for i in indices])

    def _micro_batches(self, step: int) -> list[list[int]]:
        return self.plan.micro_batches(step, self.accelerator.process_index)

    def _submit(self, step: int) -> list[Future] | None:
        """Start collating step ``step``'s micro-batches in the loader threads (one task each)."""
        if self._executor is None or step >= self.config.max_steps:
            return None
        return [self._executor.submit(self._collate, indices) for indices in self._micro_batches(step)]

    def train(self) -> None:
        """Run optimizer steps from ``state.step`` to ``max_steps``, checkpointing as configured."""
        cfg, acc = self.config, self.accelerator
        if acc is None:
            raise RuntimeError("SapRecipe.train: call setup() first")
        world = acc.num_processes
        accumulation = self.plan.accumulation_steps
        device = acc.device
        bar = None
        if cfg.logging.progress_bar and acc.is_main_process:
            from tqdm import tqdm

            # disable=None: the bar (steps, loss, samples/s, ETA) is drawn only when stderr is a terminal
            bar = tqdm(total=cfg.max_steps, initial=self.state.step, unit="step", desc="train", dynamic_ncols=True,
                       disable=None)
        # stdout not a terminal (a file, `| tee`, a scheduler's log): one line per metrics record instead
        lines = ProgressLines("train", cfg.max_steps, unit="step", initial=self.state.step,
                              enabled=acc.is_main_process and not is_terminal(sys.stdout))
        window_loss = window_tokens = 0.0
        window_samples, window_start = 0, time.perf_counter()
        run_samples, run_start = 0, window_start
        pending = self._submit(self.state.step)
        self.model.train()
        while self.state.step < cfg.max_steps:
            step = self.state.step
            if pending is not None:
                micro = [future.result() for future in pending]
            else:
                micro = [self._collate(indices) for indices in self._micro_batches(step)]
            pending = self._submit(step + 1)
            counts = torch.tensor([float(sum(b.num_target_tokens for b in micro))], device=device)
            global_tokens = acc.reduce(counts, reduction="sum").item()
            scale = world * accumulation / max(global_tokens, 1.0)
            step_loss = torch.zeros((), device=device)
            grad_norm = None
            for batch in micro:
                with acc.accumulate(self.model):
                    out = self.model(**batch.model_inputs(device), use_cache=False,
                                     logits_to_keep=batch.answer_width + 1)
                    loss_sum = answer_loss_sum(out.logits, batch.labels.to(device), batch.answer_width)
                    acc.backward(loss_sum * scale)
                    step_loss += loss_sum.detach()
                    if acc.sync_gradients:
                        if cfg.optim.max_grad_norm is not None:
                            grad_norm = acc.clip_grad_norm_(self.model.parameters(), cfg.optim.max_grad_norm)
                        self.optimizer.step()
                        self.scheduler.step()
                        self.optimizer.zero_grad(set_to_none=True)
            total_loss = acc.reduce(step_loss, reduction="sum").item()
            self.state.step += 1
            self.state.samples_seen += cfg.batch.effective_batch_size
            self.state.tokens_seen += int(global_tokens)
            window_loss += total_loss
            window_tokens += global_tokens
            window_samples += cfg.batch.effective_batch_size
            run_samples += cfg.batch.effective_batch_size
            if bar is not None:
                bar.update(1)
                run_elapsed = time.perf_counter() - run_start
                bar.set_postfix(loss=f"{total_loss / max(global_tokens, 1.0):.4f}",
                                samples_per_s=f"{run_samples / run_elapsed:.1f}" if run_elapsed > 0 else "-")
            done = self.state.step == cfg.max_steps
            if self.state.step % cfg.logging.log_every_steps == 0 or done:
                elapsed = time.perf_counter() - window_start
                record = {
                    "step": self.state.step,
                    "epoch": round(self.plan.epoch_of(self.state.step), 6),
                    "loss": window_loss / max(window_tokens, 1.0),
                    "lr": self.scheduler.get_last_lr()[0],
                    "grad_norm": None if grad_norm is None else float(grad_norm),
                    "samples_per_s": window_samples / elapsed if elapsed > 0 else None,
                    "tokens_seen": self.state.tokens_seen,
                }
                self._log(record)
                rate = record["samples_per_s"]
                lines.update(self.state.step, {"loss": f"{record['loss']:.4f}", "lr": f"{record['lr']:.2e}",
                                               "samples/s": "-" if rate is None else f"{rate:.3g}"}, force=True)
                window_loss = window_tokens = 0.0
                window_samples, window_start = 0, time.perf_counter()
            if self.validate is not None and cfg.validation.every_steps and (
                    self.state.step % cfg.validation.every_steps == 0 or done):
                self._run_validation()
            every = cfg.checkpoint.save_every_steps
            if done or (every and self.state.step % every == 0):
                self.save_checkpoint()
        if bar is not None:
            bar.close()
        self.save_final()

    def _log(self, record: dict) -> None:
        if self._metrics_file is not None:
            self._metrics_file.write(json.dumps(record) + "\n")
            self._metrics_file.flush()

    def _run_validation(self) -> None:
        acc = self.accelerator
        if acc.is_main_process:
            model = acc.unwrap_model(self.model)
            model.eval()
            with torch.no_grad():
                metrics = self.validate(model, self.tokenizer, self.state.step)
            model.train()
            self._log({"step": self.state.step, "validation": metrics})
        acc.wait_for_everyone()

    # ------------------------------------------------------------------ checkpoints
    def _save_hf(self, folder: Path) -> None:
        """Our HF format (``save_pretrained`` + tokenizer); every process must call it (FSDP gathers)."""
        acc = self.accelerator
        state_dict = acc.get_state_dict(self.model)
        if acc.is_main_process:
            acc.unwrap_model(self.model).save_pretrained(str(folder), state_dict=state_dict, safe_serialization=True)
            self.tokenizer.save_pretrained(str(folder))

    def save_checkpoint(self) -> Path:
        """Write ``checkpoints/step_XXXXXXX`` atomically and prune old ones; returns its path."""
        acc = self.accelerator
        root = self.output_dir / CHECKPOINTS_DIRNAME
        name = f"{CHECKPOINT_PREFIX}{self.state.step:0{CHECKPOINT_DIGITS}d}"
        final, tmp = root / name, root / (name + TMP_SUFFIX)
        if acc.is_main_process:
            if tmp.exists():
                shutil.rmtree(tmp)
            tmp.mkdir(parents=True)
        acc.wait_for_everyone()
        acc.save_state(str(tmp / STATE_DIRNAME))
        self._save_hf(tmp / MODEL_DIRNAME)
        acc.wait_for_everyone()
        if acc.is_main_process:
            (tmp / TRAINER_STATE_FILENAME).write_text(json.dumps(self.state.to_json(), indent=2))
            if final.exists():
                shutil.rmtree(final)
            os.replace(tmp, final)
            keep = self.config.checkpoint.keep_last
            if keep:
                for old in checkpoint_dirs(self.output_dir)[:-keep]:
                    shutil.rmtree(old)
        acc.wait_for_everyone()
        return final

    def save_final(self) -> Path:
        """The trained model in our HF format at ``output_dir/final`` (what stage 2 / the agent load)."""
        folder = self.output_dir / FINAL_DIRNAME
        self._save_hf(folder)
        self.accelerator.wait_for_everyone()
        return folder

    # ------------------------------------------------------------------ cleanup
    def cleanup(self) -> None:
        """Close files and threads and leave the process group; safe to call after a failed setup."""
        if self._executor is not None:
            self._executor.shutdown(wait=True, cancel_futures=True)
            self._executor = None
        if self._metrics_file is not None:
            self._metrics_file.close()
            self._metrics_file = None
        if getattr(self, "dataset", None) is not None:
            self.dataset.close()
        if self.accelerator is not None:
            self.accelerator.end_training()
            if torch.distributed.is_available() and torch.distributed.is_initialized():
                torch.distributed.destroy_process_group()
