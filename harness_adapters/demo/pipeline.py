"""The embedded end-to-end demo (``tagavlm demo``, what ``make demo`` runs).

On a machine with no Matterport data and no GPU it shows the whole system working, in phases:

1. **world**: the synthetic house world (:mod:`harness_adapters.synthetic`) in the real
   connectivity / R2R / image-store formats;
2. **sap**: SAP samples of its ``train`` split (:mod:`harness_adapters.builtin.sap_builder`);
3. **tokenizer**: a small byte-level BPE trained on the world's instructions and prompts
   (:func:`tagavlm_plugin.tokenization.train_tiny_tokenizer`);
4. **train**: the tiny TagaVLM and its no-STAR ablation, each trained the same way through the SAP
   recipe (:class:`tagavlm_plugin.training.recipe.SapRecipe`, called from Python, not a CLI), with
   the vision tower trainable since nothing is pretrained; with ``train.parallel`` both train at
   the same time, one process each (:func:`train_variants`);
5. **eval**: both models and the ``random`` / ``stop`` / ``shortest`` baselines on synthetic
   ``val_unseen`` through the built-in harness (:func:`harness_adapters.builtin.evaluate.run_evaluation`);
6. **report**: one table (printed; each agent's SR and SPL with the paired bootstrap 95% interval
   of its difference from ``random``, :mod:`harness_adapters.analysis.compare`), ``metrics.json``,
   ``table.md``, a bar chart, top-down maps of a few episodes and ``report.html``
   (:mod:`harness_adapters.analysis.report`, :mod:`harness_adapters.analysis.plotting`).

Every expensive product is cached under the cache folder (``--cache``, ``$TAGAVLM_CACHE`` or
``.cache/demo``) in a sub-folder named by the hash of everything that determines it, so a second
run with the same config only evaluates, and a changed field retrains exactly what it affects.

    tagavlm demo                                  # the preset (eval_configs/demo.yaml)
    tagavlm demo --set train.max_steps=20 --set world.seen_houses=2   # a quick look
"""
from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator

from harness_adapters.synthetic.render import RenderConfig
from harness_adapters.synthetic.world import WorldConfig
from tagavlm_plugin.config_utils import ConfigError, apply_overrides, from_dict, read_yaml, to_dict
from tagavlm_plugin.prompt import PromptConfig

DEFAULT_DEMO_CONFIG = Path("eval_configs/demo.yaml")
"""The shipped demo preset; its values equal the defaults of :class:`DemoConfig`."""
CACHE_ENV = "TAGAVLM_CACHE"
DEFAULT_CACHE_DIR = Path(".cache/demo")
DEFAULT_OUTPUT_DIR = Path("runs/demo")
DEMO_OUTPUT_MARKERS = ("runs", "report")
"""What only a demo writes into its output folder (a non-empty folder without them is refused)."""
EVAL_SPLIT = "val_unseen"
"""The demo reports on houses never seen in training, like R2R's val unseen."""
BASELINES = ("random", "stop", "shortest")
MODEL_VARIANTS = ("tagavlm", "tagavlm_no_star")
"""Agent names in the table: the full model and the same model trained without STAR-Att."""
DONE_FILE = "demo_done.json"
"""Written into a cache entry when it is complete; an entry without it is rebuilt."""
HASH_CHARS = 12
TOKENIZER_PROMPT_SAMPLES = 400
"""SAP samples whose full prompt text is added to the tokenizer's training text (the system prompt
and the node markup then become a few tokens each); instructions are all added."""
MAX_RENDER_WORKERS = 4
"""Processes that render the world's houses (one per core up to this); every house is a function of
``(seed, index)``, so the images are the same bytes for any count."""
PAIRED_REFERENCE = "random"
"""The table's interval columns give each agent's SR / SPL difference from this baseline."""
ALL_TRAINABLE = ["vision_tower", "projector", "image_newline", "llm", "star"]
"""Nothing is pretrained in the demo, so every part is trained (the paper freezes SigLIP)."""


# --------------------------------------------------------------------------- config
@dataclass
class DemoModelSection:
    """The tiny TagaVLM: fields of ``tagavlm_plugin.presets.tiny_config``."""

    vocab_size: int = 1024
    """Size of the BPE trained on the world's text (ChatML specials and ``<image>`` included)."""
    vision: dict[str, Any] = field(default_factory=lambda: {
        "hidden_size": 64, "intermediate_size": 128, "num_hidden_layers": 3, "num_attention_heads": 4,
        "image_size": 48, "patch_size": 8,
    })
    """SigLIP overrides (``presets.TINY_VISION``): 48 px images, 6x6 patch grid."""
    text: dict[str, Any] = field(default_factory=lambda: {
        "hidden_size": 128, "intermediate_size": 256, "num_hidden_layers": 3, "num_attention_heads": 4,
        "num_key_value_heads": 2, "max_position_embeddings": 4096,
    })
    """Qwen2 overrides (``presets.TINY_TEXT``); ``vocab_size`` comes from the tokenizer."""
    pool_stride: int = 6
    """6x6 grid pooled with stride 6 -> 1 + newline = 2 visual tokens per node image: steps ~20%
    faster than stride 3 (2x2 + newline = 5 tokens), which scored no better in the same steps."""
    star_init: str = "zero"
    """STAR starts as the plain model (``zero``) or from N(0, 0.02) (``normal``)."""

    def __post_init__(self) -> None:
        if self.vocab_size < 300:
            raise ConfigError(f"model.vocab_size: must be >= 300 (256 bytes + specials), got {self.vocab_size}")
        if self.pool_stride < 1:
            raise ConfigError(f"model.pool_stride: must be >= 1, got {self.pool_stride}")
        for key in ("vocab_size", "image_token_id"):
            if key in self.text:
                raise ConfigError(f"model.text.{key}: set by the tokenizer, not by the config")


@dataclass
class DemoTrainSection:
    """The SAP recipe's optimisation for both model variants (``training.config.TrainConfig``)."""

    max_steps: int = 600
    """About 6 minutes on 2 CPU cores for both variants trained at once (``parallel``)."""
    lr: float = 1e-3
    """Much larger than the paper's 1e-5: training from scratch, not fine-tuning."""
    warmup_ratio: float = 0.05
    weight_decay: float = 0.01
    effective_batch_size: int = 16
    per_device_batch_size: int = 16
    seed: int = 0
    num_workers: int = 1
    """Background threads that collate the next step while the model trains."""
    threads: int = 1
    """Torch threads of each variant's training, in parallel or in turn, whatever the machine's cores.
    The thread count changes float rounding, hence the checkpoint's bytes and the table: fixed here
    (and part of the cache key), the weights no longer depend on the core count or on ``parallel``.
    One is also the fast choice for the tiny model (see ``parallel``)."""
    parallel: bool = True
    """Train the model variants at the same time, one process each (on 2 cores 1.18x the steps per
    second of training them in turn with both cores each, ``benchmarks/demo_training.py``: the tiny
    model uses one core better than two). Off, or with fewer cores than variants, they train in turn
    (with ``threads`` threads either way, so the weights are the same)."""

    def __post_init__(self) -> None:
        if self.max_steps < 1:
            raise ConfigError(f"train.max_steps: must be >= 1, got {self.max_steps}")
        if self.threads < 1:
            raise ConfigError(f"train.threads: must be >= 1, got {self.threads}")
        if not self.lr > 0:
            raise ConfigError(f"train.lr: must be > 0, got {self.lr}")
        if self.effective_batch_size % self.per_device_batch_size:
            raise ConfigError(
                f"train.effective_batch_size: {self.effective_batch_size} is not a multiple of "
                f"train.per_device_batch_size ({self.per_device_batch_size})")


@dataclass
class DemoEvalSection:
    """Evaluation on synthetic ``val_unseen`` and the report."""

    baselines: list[str] = field(default_factory=lambda: list(BASELINES))
    """Baseline agents of the built-in harness shown next to TagaVLM."""
    no_star_ablation: bool = True
    """Also train and evaluate the model without STAR-Att."""
    max_episodes: int | None = None
    """Evaluate only the first N episodes (``null``: the whole split)."""
    batch_size: int = 8
    """Episodes stepped together (does not change results)."""
    plot_episodes: int = 4
    """Episode maps in the report (picked to show successes, failures and backtracking)."""
    seed: int = 0
    """Seed of the random baseline."""

    def __post_init__(self) -> None:
        unknown = [b for b in self.baselines if b not in BASELINES]
        if unknown:
            raise ConfigError(f"eval.baselines: unknown baseline {unknown[0]!r} (choose from {', '.join(BASELINES)})")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ConfigError(f"eval.max_episodes: must be >= 1 or null, got {self.max_episodes}")
        if self.plot_episodes < 0:
            raise ConfigError(f"eval.plot_episodes: must be >= 0, got {self.plot_episodes}")


DEMO_SYSTEM_PROMPT = ("You are a navigation agent. Follow the instruction in <nav></nav>. "
                      "Answer <node>i</node> to go to node i, or <stop>.")
"""The demo's short system prompt. The model is trained from scratch, so the default prompt's long
role/rules text carries no information for it, yet it was 290 of the ~520 tokens of a sample:
replacing it (a ``PromptConfig`` field, used identically by training and the agent) halves the
cost of a training step."""


def _default_prompt() -> PromptConfig:
    return PromptConfig(system_prompt=DEMO_SYSTEM_PROMPT)


def _default_world() -> WorldConfig:
    # Paths are cheap (rendering is per house): 40 houses x 24 paths beat x 6 and x 12 in the same
    # steps. 32 unseen houses x 6 paths x 3 instructions = 576 val_unseen episodes: with the 144 of
    # 8 houses, seeds of the same training scored 7-24 SR (one path's three instructions mostly end
    # alike, so the 144 episodes were ~48 independent ones).
    return WorldConfig(seed=0, seen_houses=40, unseen_houses=32, train_paths_per_house=24, val_paths_per_house=6,
                       render=RenderConfig())


@dataclass
class DemoConfig:
    """Everything ``tagavlm demo`` does (``eval_configs/demo.yaml``; ``--set key=value``)."""

    world: WorldConfig = field(default_factory=_default_world)
    """The synthetic world (``harness_adapters.synthetic.WorldConfig``)."""
    model: DemoModelSection = field(default_factory=DemoModelSection)
    train: DemoTrainSection = field(default_factory=DemoTrainSection)
    eval: DemoEvalSection = field(default_factory=DemoEvalSection)
    prompt: PromptConfig = field(default_factory=_default_prompt)
    """INP variant, shared by training and the agent (the same builder makes both prompts)."""
    cache_dir: Path | None = None
    """World, samples, tokenizer and checkpoints; default ``$TAGAVLM_CACHE`` or ``.cache/demo``."""
    output_dir: Path = DEFAULT_OUTPUT_DIR
    """Evaluation runs (``runs/{agent}``) and the report (``report/``)."""

    def resolved_cache_dir(self) -> Path:
        if self.cache_dir is not None:
            return Path(self.cache_dir)
        env = os.environ.get(CACHE_ENV)
        return Path(env) if env else DEFAULT_CACHE_DIR


def load_demo_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None,
                     cache_dir: Path | None = None, output_dir: Path | None = None) -> DemoConfig:
    """The demo config: :class:`DemoConfig` defaults, then an optional YAML file, then ``key=value``
    overrides, then the CLI folders.

    Layered on the defaults (not on empty sections) so that ``--set world.seen_houses=4`` keeps
    the demo's other world fields instead of falling back to ``WorldConfig``'s own defaults.
    """
    data = to_dict(DemoConfig())
    if path is not None:
        data = _merged(data, read_yaml(path))
    data = apply_overrides(data, list(overrides or []))
    if cache_dir is not None:
        data["cache_dir"] = str(cache_dir)
    if output_dir is not None:
        data["output_dir"] = str(output_dir)
    try:
        return from_dict(DemoConfig, data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}" if path is not None else str(exc)) from None


def _merged(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    """``update`` laid over ``base``, section by section (mappings merge, other values replace)."""
    out = dict(base)
    for key, value in update.items():
        out[key] = _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _hash(payload: Any) -> str:
    text = json.dumps(payload, sort_keys=True, default=str)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()[:HASH_CHARS]


# --------------------------------------------------------------------------- result
@dataclass
class DemoResult:
    """What :func:`run_demo` produced."""

    metrics: dict[str, dict[str, Any]]
    """Agent name -> the harness's metrics.json (DUET keys, rates x100)."""
    table_markdown: str
    report: Any
    """:class:`harness_adapters.analysis.report.ReportPaths`."""
    timings: dict[str, float]
    """Seconds per phase (cached phases take almost none)."""
    cached: dict[str, bool]
    """Phase -> whether its product came from the cache."""
    checkpoints: dict[str, Path]


Log = Callable[[str], None]


def _stderr_log(message: str) -> None:
    print(f"[demo] {message}", file=sys.stderr, flush=True)


def _is_done(folder: Path) -> bool:
    return (folder / DONE_FILE).is_file()


def _mark_done(folder: Path, info: dict[str, Any]) -> None:
    (folder / DONE_FILE).write_text(json.dumps(info, indent=2, default=str) + "\n", encoding="utf-8")


def _fresh(folder: Path) -> Path:
    """An empty folder at ``folder`` (a half-built cache entry from a killed run is removed)."""
    if folder.exists():
        shutil.rmtree(folder)
    folder.mkdir(parents=True)
    return folder


# --------------------------------------------------------------------------- phases
def ensure_world_cached(cfg: DemoConfig, cache: Path, log: Log | None = None) -> Any:
    """The world of ``cfg.world`` under ``cache/world/{fingerprint}`` (generated when missing);
    ``log`` gets a ``world: house k/n ... ETA`` line every 15 s while it renders (and after the last house)."""
    from harness_adapters.synthetic.world import ensure_world
    from tagavlm_plugin.progress import ProgressLines

    workers = max(1, min(MAX_RENDER_WORKERS, os.cpu_count() or 1))  # the files do not depend on it
    lines: ProgressLines | None = None

    def progress(done: int, total: int) -> None:
        nonlocal lines
        if lines is None:
            lines = ProgressLines("world", total, unit="house", enabled=True, emit=log)
        lines.update(done)

    return ensure_world(cache / "world" / cfg.world.fingerprint(), cfg.world, workers=workers,
                        progress=progress if log is not None else None)


def ensure_sap_samples(world: Any, cache: Path) -> tuple[Path, bool]:
    """SAP samples of the world's ``train`` split; ``(folder, was_cached)``."""
    from harness_adapters.builtin.sap_builder import SapBuildConfig, build_sap, r2r_split_source

    folder = cache / "sap" / world.fingerprint
    if _is_done(folder):
        return folder, True
    _fresh(folder)
    report = build_sap(SapBuildConfig(sources=(r2r_split_source(world.root, "train"),)), folder)
    _mark_done(folder, dataclasses.asdict(report))
    return folder, False


def tokenizer_texts(world: Any, sap_folder: Path, prompt: PromptConfig) -> list[str]:
    """Training text of the demo tokenizer: every train instruction, plus the prompts of the first
    :data:`TOKENIZER_PROMPT_SAMPLES` SAP samples (built by the shared prompt builder) and their answers."""
    from tagavlm_plugin.training.dataset import SapDataset

    items = json.loads(world.annotation_file("train").read_text(encoding="utf-8"))
    texts = [instruction for item in items for instruction in item["instructions"]]
    dataset = SapDataset([sap_folder], prompt)
    try:
        for index in range(min(len(dataset), TOKENIZER_PROMPT_SAMPLES)):
            example = dataset[index]
            texts.append(example.prompt.text + example.answer)
    finally:
        dataset.close()
    return texts


def ensure_tokenizer(cfg: DemoConfig, world: Any, sap_folder: Path, cache: Path) -> tuple[Path, bool]:
    """The BPE of the demo, saved with ``save_pretrained``; ``(folder, was_cached)``."""
    from tagavlm_plugin.tokenization import train_tiny_tokenizer

    key = _hash({"world": world.fingerprint, "vocab": cfg.model.vocab_size, "prompt": to_dict(cfg.prompt),
                 "samples": TOKENIZER_PROMPT_SAMPLES})
    folder = cache / "tokenizer" / key
    if _is_done(folder):
        return folder, True
    _fresh(folder)
    tokenizer = train_tiny_tokenizer(tokenizer_texts(world, sap_folder, cfg.prompt), vocab_size=cfg.model.vocab_size)
    tokenizer.save_pretrained(str(folder))
    _mark_done(folder, {"vocab_size": len(tokenizer)})
    return folder, False


def train_config(cfg: DemoConfig, variant: str, world: Any, sap_folder: Path, tokenizer: Path,
                 output_dir: Path) -> Any:
    """The :class:`~tagavlm_plugin.training.config.TrainConfig` of one model variant."""
    from tagavlm_plugin.training.config import (
        BatchSection,
        CheckpointSection,
        DataSection,
        LoggingSection,
        ModelSection,
        OptimSection,
        TrainConfig,
    )

    if variant not in MODEL_VARIANTS:
        raise ValueError(f"unknown model variant {variant!r} (expected one of {MODEL_VARIANTS})")
    m, t = cfg.model, cfg.train
    overrides: dict[str, Any] = {
        "vision": dict(m.vision), "text": dict(m.text), "pool_stride": m.pool_stride, "star_init": m.star_init,
        "vision_trainable": True, "star_enabled": variant == "tagavlm",
    }
    trainable = [p for p in ALL_TRAINABLE if p != "star" or variant == "tagavlm"]
    return TrainConfig(
        max_steps=t.max_steps,
        seed=t.seed,
        model=ModelSection(preset="tiny", preset_overrides=overrides, tokenizer=tokenizer, trainable=trainable),
        data=DataSection(train=[sap_folder], image_store=world.image_store_config(cache_size=4096),
                         prompt=cfg.prompt, num_workers=t.num_workers),
        optim=OptimSection(lr=t.lr, warmup_ratio=t.warmup_ratio, weight_decay=t.weight_decay),
        batch=BatchSection(effective_batch_size=t.effective_batch_size,
                           per_device_batch_size=t.per_device_batch_size),
        checkpoint=CheckpointSection(output_dir=output_dir, save_every_steps=0, keep_last=1, resume="never"),
        logging=LoggingSection(log_every_steps=max(1, t.max_steps // 20), progress_bar=True),
    )


def train_key(cfg: DemoConfig, variant: str, world: Any, tokenizer: Path) -> str:
    """Cache key of a trained model: everything that changes its weights (``train.parallel`` only
    decides where it trains)."""
    train = {k: v for k, v in to_dict(cfg.train).items() if k != "parallel"}
    return _hash({"variant": variant, "world": world.fingerprint, "tokenizer": tokenizer.name,
                  "model": to_dict(cfg.model), "train": train, "prompt": to_dict(cfg.prompt)})


def train_run_dir(cfg: DemoConfig, variant: str, world: Any, tokenizer: Path, cache: Path) -> Path:
    """The cache folder of one trained variant (its checkpoint is ``final/`` inside)."""
    return cache / "train" / f"{variant}-{train_key(cfg, variant, world, tokenizer)}"


def ensure_trained(cfg: DemoConfig, variant: str, world: Any, sap_folder: Path, tokenizer: Path, cache: Path,
                   retrain: bool = False, progress_bar: bool = True) -> tuple[Path, bool]:
    """Train ``variant`` (or reuse its cached checkpoint); ``(checkpoint folder, was_cached)``."""
    from tagavlm_plugin.training.recipe import FINAL_DIRNAME, SapRecipe

    run_dir = train_run_dir(cfg, variant, world, tokenizer, cache)
    final = run_dir / FINAL_DIRNAME
    if _is_done(run_dir) and not retrain:
        return final, True
    _fresh(run_dir)
    config = train_config(cfg, variant, world, sap_folder, tokenizer, run_dir)
    if not progress_bar:
        config = dataclasses.replace(config, logging=dataclasses.replace(config.logging, progress_bar=False))
    recipe = SapRecipe(config)
    started = time.perf_counter()
    with torch_threads(cfg.train.threads):
        try:
            recipe.setup()
            recipe.train()
        finally:
            recipe.cleanup()
    _mark_done(run_dir, {"seconds": time.perf_counter() - started, "steps": cfg.train.max_steps})
    return final, False


@contextlib.contextmanager
def torch_threads(count: int) -> Iterator[None]:
    """Run the block with ``count`` torch intra-op threads, then restore the previous count."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def usable_cores() -> int:
    """CPU cores this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _train_worker(cfg: DemoConfig, variant: str, world: Any, sap_folder: Path, tokenizer: Path, cache: Path,
                  retrain: bool) -> tuple[Path, float]:
    """One variant's training in a child process of :func:`train_variants`: (checkpoint, seconds)."""
    started = time.perf_counter()
    final, _ = ensure_trained(cfg, variant, world, sap_folder, tokenizer, cache, retrain, progress_bar=False)
    return final, time.perf_counter() - started


def _training_progress(cfg: DemoConfig, run_dirs: dict[str, Path]) -> str:
    """``tagavlm 120/400, tagavlm_no_star 118/400`` from the runs' ``metrics.jsonl`` logs."""
    parts = []
    for variant, run_dir in run_dirs.items():
        step = 0
        try:
            lines = (run_dir / "metrics.jsonl").read_text(encoding="utf-8").splitlines()
            if lines:
                step = int(json.loads(lines[-1]).get("step", 0))
        except (OSError, ValueError):  # not written yet, or a line caught mid-write
            pass
        parts.append(f"{variant} {step}/{cfg.train.max_steps}")
    return ", ".join(parts)


def train_variants(cfg: DemoConfig, variants: list[str], world: Any, sap_folder: Path, tokenizer: Path,
                   cache: Path, retrain: bool = False, log: Log | None = None,
                   poll_s: float = 15.0) -> dict[str, tuple[Path, bool, float]]:
    """Train (or reuse) every variant: ``variant -> (checkpoint, was_cached, seconds)``.

    With ``cfg.train.parallel``, two or more variants to train and at least as many cores, each trains
    in its own process (``spawn``), and progress is logged every
    ``poll_s`` seconds from the runs' metrics logs. A variant that fails does not stop the others:
    they finish and are cached, then a RuntimeError names every failed variant and its error.
    """
    from tagavlm_plugin.training.recipe import FINAL_DIRNAME

    log = log or _stderr_log
    out: dict[str, tuple[Path, bool, float]] = {}
    run_dirs = {v: train_run_dir(cfg, v, world, tokenizer, cache) for v in variants}
    todo = []
    for variant in variants:
        if _is_done(run_dirs[variant]) and not retrain:
            out[variant] = (run_dirs[variant] / FINAL_DIRNAME, True, 0.0)
            log(f"train: {variant} cached ({run_dirs[variant]})")
        else:
            todo.append(variant)
    cores = usable_cores()
    if not cfg.train.parallel or len(todo) < 2 or cores < len(todo):
        for variant in todo:
            log(f"train: {variant}, {cfg.train.max_steps} steps of {cfg.train.effective_batch_size} samples")
            started = time.perf_counter()
            final, _ = ensure_trained(cfg, variant, world, sap_folder, tokenizer, cache, retrain)
            out[variant] = (final, False, time.perf_counter() - started)
        return {v: out[v] for v in variants}

    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    threads = cfg.train.threads
    log(f"train: {', '.join(todo)} at the same time ({len(todo)} processes x {threads} thread"
        f"{'s' if threads > 1 else ''}), {cfg.train.max_steps} steps of {cfg.train.effective_batch_size} samples each")
    errors: list[tuple[str, BaseException]] = []
    with ProcessPoolExecutor(max_workers=len(todo), mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(_train_worker, cfg, v, world, sap_folder, tokenizer, cache, retrain): v
                   for v in todo}
        pending = set(futures)
        while pending:
            finished, pending = wait(pending, timeout=poll_s, return_when=FIRST_COMPLETED)
            for future in finished:
                variant = futures[future]
                try:
                    final, seconds = future.result()
                except BaseException as exc:  # noqa: BLE001 - reported after the others finish
                    errors.append((variant, exc))
                    log(f"train: {variant} failed: {exc}")
                    continue
                out[variant] = (final, False, seconds)
                log(f"train: {variant} done in {seconds:.0f} s")
            if pending:
                log(f"train: {_training_progress(cfg, {futures[f]: run_dirs[futures[f]] for f in pending})}")
    if errors:
        failed = "; ".join(f"{variant}: {exc}" for variant, exc in sorted(errors, key=lambda e: variants.index(e[0])))
        raise RuntimeError(f"training failed ({failed})") from errors[0][1]
    return {v: out[v] for v in variants}


def evaluate_agent(cfg: DemoConfig, agent: str, world: Any, output: Path,
                   agent_options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Run ``agent`` on synthetic val_unseen into ``output`` (a fresh folder); its metrics.json."""
    import io

    from harness_adapters.builtin.evaluate import EvalConfig, run_evaluation

    if output.exists():
        shutil.rmtree(output)  # checkpoints may have changed; evaluation is cheap next to training
    eval_cfg = EvalConfig(
        agent=agent, split=EVAL_SPLIT, data_dir=world.root, output=output, batch_size=cfg.eval.batch_size,
        max_episodes=cfg.eval.max_episodes, seed=cfg.eval.seed, agent_options=dict(agent_options or {}),
        progress=True,
    )
    outcome = run_evaluation(eval_cfg, stream=io.StringIO())
    if outcome.metrics is None:
        raise RuntimeError(f"evaluation of {agent} on {EVAL_SPLIT} produced no metrics (no ground truth?)")
    return outcome.metrics


def tagavlm_agent_options(cfg: DemoConfig, checkpoint: Path, world: Any) -> dict[str, Any]:
    """``agent_options`` of the built-in harness's ``tagavlm`` agent for a demo checkpoint."""
    return {
        "checkpoint": str(checkpoint),
        "image_store": to_dict(world.image_store_config(cache_size=4096)),
        "prompt": to_dict(cfg.prompt),
        "batch_size": cfg.eval.batch_size,
        "device": "cpu",
    }


def pick_episodes(results_path: Path, count: int) -> list[str]:
    """Episodes worth a picture: alternately a success and a failure, those with a backtrack first."""
    from harness_adapters.analysis.plotting import agent_hops, nested_path, read_results

    if count == 0:
        return []
    records = read_results(results_path)

    def backtracks(record: dict) -> int:
        return sum(h.backtrack for h in agent_hops(nested_path(record["trajectory"])))

    def succeeded(record: dict) -> bool:
        return bool(record.get("metrics", {}).get("success"))

    ranked = sorted(records, key=lambda r: -backtracks(r))  # stable: file order within ties
    wins = [r for r in ranked if succeeded(r)]
    losses = [r for r in ranked if not succeeded(r)]
    chosen: list[str] = []
    while len(chosen) < count and (wins or losses):
        for pool in (wins, losses):
            if pool and len(chosen) < count:
                chosen.append(pool.pop(0)["instr_id"])
    return chosen


def paired_against_reference(runs: Path, agents: list[str], reference: str = PAIRED_REFERENCE) -> Any:
    """Each agent's SR / SPL difference from ``reference`` with its paired bootstrap 95% interval over
    paths (:func:`harness_adapters.analysis.compare.compare_split` on the runs' ``results.jsonl``), or
    ``None`` when ``reference`` was not evaluated."""
    from harness_adapters.analysis.compare import compare_split, load_results

    if reference not in agents:
        return None
    return compare_split([load_results(runs / agent, name=agent) for agent in agents], reference)


def interval_cells(paired: Any) -> dict[str, dict[str, str]]:
    """``agent -> column -> "+12.10 [+8.02, +16.31]"`` for the report's interval columns."""
    if paired is None:
        return {}
    return {agent: {column: iv.text() for column, iv in ivs.items()} for agent, ivs in paired.paired.items()}


def weights_build(cfg: DemoConfig) -> dict[str, Any]:
    """What fixes the trained weights besides the config: the torch build and the instruction set its
    CPU kernels use (``torch.backends.cpu.get_cpu_capability()``: ``AVX2``, ``AVX512``, ...), at
    ``train.threads`` threads. Another build or instruction set changes them by float rounding; the core
    count does not. Recorded in the report so two demo tables can be compared."""
    import platform

    import torch

    return {"torch": torch.__version__, "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "cpu": _cpu_model() or platform.machine(), "train_threads": cfg.train.threads}


def _cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``; empty elsewhere)."""
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def weights_build_line(build: dict[str, Any]) -> str:
    """One sentence naming :func:`weights_build`'s fields (the report's note and the CLI's last lines)."""
    return (f"Weights trained with torch {build['torch']}, CPU capability {build['cpu_capability']} "
            f"({build['cpu']}), {build['train_threads']} thread(s); another torch build or instruction set "
            "trains other weights (float rounding), so compare tables byte for byte only between runs that "
            "print the same line.")


def write_demo_report(cfg: DemoConfig, world: Any, metrics: dict[str, dict[str, Any]], runs: Path,
                      extra: dict[str, Any], paired: Any = None) -> Any:
    """The report folder from the evaluation runs (episode maps of the full model)."""
    from harness_adapters.analysis.plotting import plot_results
    from harness_adapters.analysis.report import REPORT_FILES, write_report
    from harness_adapters.builtin.evaluate import RESULTS_FILE

    folder = Path(cfg.output_dir) / "report"
    episodes_dir = folder / REPORT_FILES["episodes"]
    if episodes_dir.exists():
        shutil.rmtree(episodes_dir)
    shown = "tagavlm" if "tagavlm" in metrics else next(iter(metrics))
    results = runs / shown / RESULTS_FILE
    chosen = pick_episodes(results, cfg.eval.plot_episodes)
    pngs = plot_results(results, world.root, episodes_dir, split=EVAL_SPLIT, instr_ids=chosen) if chosen else []
    captions = [f"{shown}: episode {p.stem}" for p in pngs]
    notes = [
        f"Synthetic world {world.fingerprint}: {len(world.scans['train'])} training houses, "
        f"{len(world.scans[EVAL_SPLIT])} unseen evaluation houses, {metrics[shown]['episodes']} "
        f"{EVAL_SPLIT} episodes. Rates x100, lengths in metres.",
    ]
    if "build" in extra:
        notes.append(weights_build_line(extra["build"]))
    if paired is not None:
        notes.append(f"Δ columns: difference from {paired.reference} on the same episodes with a paired bootstrap "
                     f"95% interval that resamples paths (a path's instructions are not independent).")
    return write_report(folder, metrics, list(zip(pngs, captions)), title="TagaVLM demo: synthetic val_unseen",
                        notes=notes, extra=extra, intervals=interval_cells(paired),
                        reference=paired.reference if paired is not None else None)


def run_demo(cfg: DemoConfig, retrain: bool = False, log: Log = _stderr_log) -> DemoResult:
    """All phases of the demo (see the module docstring); cached products are reused.

    ``output_dir`` is checked and locked for the run (``builtin.run_folder``): a second demo into
    it is refused with the holder's PID, and a non-empty folder that is not a demo output is refused.
    """
    from harness_adapters.builtin.run_folder import open_run_folder

    with open_run_folder(cfg.output_dir, "demo", DEMO_OUTPUT_MARKERS, what="output_dir"):
        return _run_demo(cfg, retrain, log)


def _run_demo(cfg: DemoConfig, retrain: bool, log: Log) -> DemoResult:
    """:func:`run_demo` inside its locked output folder."""
    from harness_adapters.analysis.report import markdown_table, table_row

    cache = cfg.resolved_cache_dir()
    runs = Path(cfg.output_dir) / "runs"
    timings: dict[str, float] = {}
    cached: dict[str, bool] = {}

    def phase(name: str, message: str):
        log(message)
        return name, time.perf_counter()

    name, t0 = phase("world", f"world: {cfg.world.seen_houses} seen + {cfg.world.unseen_houses} unseen houses "
                              f"(cache {cache})")
    world_was_cached = (cache / "world" / cfg.world.fingerprint() / "world.json").is_file()
    world = ensure_world_cached(cfg, cache, log)
    timings[name], cached[name] = time.perf_counter() - t0, world_was_cached

    name, t0 = phase("sap", f"sap: samples of {world.num_paths['train']} train paths")
    sap_folder, cached[name] = ensure_sap_samples(world, cache)
    timings[name] = time.perf_counter() - t0

    name, t0 = phase("tokenizer", f"tokenizer: BPE with {cfg.model.vocab_size} entries")
    tokenizer, cached[name] = ensure_tokenizer(cfg, world, sap_folder, cache)
    timings[name] = time.perf_counter() - t0

    variants = [v for v in MODEL_VARIANTS if v == "tagavlm" or cfg.eval.no_star_ablation]
    checkpoints: dict[str, Path] = {}
    t0 = time.perf_counter()
    for variant, (final, was_cached, seconds) in train_variants(cfg, variants, world, sap_folder, tokenizer, cache,
                                                                retrain, log).items():
        checkpoints[variant], cached[f"train_{variant}"], timings[f"train_{variant}"] = final, was_cached, seconds
    timings["train"] = time.perf_counter() - t0

    metrics: dict[str, dict[str, Any]] = {}
    for agent in [*variants, *cfg.eval.baselines]:
        name, t0 = phase(f"eval_{agent}", f"eval: {agent} on {EVAL_SPLIT}")
        if agent in checkpoints:
            options = tagavlm_agent_options(cfg, checkpoints[agent], world)
            metrics[agent] = evaluate_agent(cfg, "tagavlm", world, runs / agent, options)
        else:
            metrics[agent] = evaluate_agent(cfg, agent, world, runs / agent)
        timings[name] = time.perf_counter() - t0

    name, t0 = phase("report", f"report: {Path(cfg.output_dir) / 'report'}")
    paired = paired_against_reference(runs, list(metrics))
    extra = {"config": to_dict(cfg), "world_fingerprint": world.fingerprint, "timings_s": timings,
             "cached": cached, "checkpoints": {k: str(v) for k, v in checkpoints.items()},
             "paired": paired.to_dict() if paired is not None else None, "build": weights_build(cfg)}
    report = write_demo_report(cfg, world, metrics, runs, extra, paired)
    timings[name] = time.perf_counter() - t0
    table = markdown_table({agent: table_row(m, source=f"metrics of {agent}") for agent, m in metrics.items()},
                           intervals=interval_cells(paired), reference=PAIRED_REFERENCE)
    return DemoResult(metrics=metrics, table_markdown=table, report=report, timings=timings, cached=cached,
                      checkpoints=checkpoints)


__all__ = [
    "DEFAULT_DEMO_CONFIG", "DemoConfig", "DemoEvalSection", "DemoModelSection", "DemoResult", "DemoTrainSection",
    "ensure_trained", "load_demo_config", "paired_against_reference", "pick_episodes", "run_demo", "train_config",
    "train_run_dir", "train_variants", "usable_cores", "weights_build", "weights_build_line",
]
