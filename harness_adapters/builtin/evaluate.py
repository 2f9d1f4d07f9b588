"""``tagavlm eval``: run an agent on an R2R split in the built-in harness, resumably.

    tagavlm eval --config eval_configs/baseline_shortest_val_unseen.yaml
    tagavlm eval --agent random --split val_unseen --data-dir ../shared/data --output runs/random

The output folder holds ``run.json`` (the resolved config), ``results.jsonl`` (one line per
finished episode, appended and flushed as it finishes: ``instr_id``, ``trajectory``, the
submission triples and the episode's metrics), ``metrics.json`` (DUET's keys, rates x100, plus
``official``) and ``submit_{split}.json``. Rerunning into the same folder skips the finished
episodes; a line cut short by a kill is dropped and its episode rerun. A folder written by a run
with another agent, split, seed, decision budget or agent options is refused.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tagavlm_plugin.config_utils import ConfigError, load_config, to_dict
from tagavlm_plugin.constants import MAX_DECISIONS

DATA_DIR_ENV = "TAGAVLM_DATA_DIR"
RUN_FILE = "run.json"
RESULTS_FILE = "results.jsonl"
METRICS_FILE = "metrics.json"
SUBMISSION_FILE = "submit_{split}.json"
DEFAULT_OUTPUT_ROOT = Path("runs")
IDENTITY_FIELDS = ("agent", "split", "seed", "max_decisions", "agent_options")
"""Fields that must match to resume into an existing output folder (they change the results)."""


@dataclass
class EvalConfig:
    """One evaluation run of the built-in harness (YAML file, flags and ``--set key=value``)."""

    agent: str = "shortest"
    """Registered agent name (``shortest``, ``random``, ``stop``, ``tagavlm``, ...)."""
    split: str = "val_unseen"
    """Annotation split: ``{data_dir}/r2r/R2R_{split}.json`` must exist."""
    data_dir: Path | None = None
    """Folder with ``r2r/`` and ``connectivity/``; default ``$TAGAVLM_DATA_DIR``."""
    output: Path | None = None
    """Output folder; default ``runs/{agent}_{split}``. Reusing it resumes the run."""
    batch_size: int = 8
    """Episodes stepped together (the agent's ``act_batch`` size); does not change results."""
    max_decisions: int = MAX_DECISIONS
    """Decision budget per episode (DUET: 15); the last decision is a forced stop."""
    max_episodes: int | None = None
    """Run only the first N episodes of the split (smoke tests); ``None`` = all."""
    seed: int = 0
    """Seed for stochastic agents (the random baseline)."""
    agent_options: dict[str, Any] = field(default_factory=dict)
    """Options for the agent, validated by its factory (e.g. ``agent_options.max_moves``)."""
    progress: bool = True
    """Show a tqdm progress bar."""

    def __post_init__(self) -> None:
        if not self.agent:
            raise ConfigError("agent: must be a non-empty agent name")
        if not self.split:
            raise ConfigError("split: must be a non-empty split name")
        if self.batch_size < 1:
            raise ConfigError(f"batch_size: must be >= 1, got {self.batch_size}")
        if self.max_decisions < 1:
            raise ConfigError(f"max_decisions: must be >= 1, got {self.max_decisions}")
        if self.max_episodes is not None and self.max_episodes < 1:
            raise ConfigError(f"max_episodes: must be >= 1 or null, got {self.max_episodes}")

    def resolved_data_dir(self) -> Path:
        """``data_dir`` or ``$TAGAVLM_DATA_DIR``, checked to hold ``r2r/`` and ``connectivity/``."""
        data_dir = self.data_dir
        if data_dir is None:
            env = os.environ.get(DATA_DIR_ENV)
            if not env:
                raise ConfigError(f"data_dir: not set; pass --data-dir DIR or set {DATA_DIR_ENV}")
            data_dir = Path(env)
        for sub in ("r2r", "connectivity"):
            if not (data_dir / sub).is_dir():
                raise ConfigError(f"data_dir: {data_dir / sub} not found (expected a folder with r2r/ and connectivity/)")
        return data_dir

    def resolved_output(self) -> Path:
        return self.output if self.output is not None else DEFAULT_OUTPUT_ROOT / f"{self.agent}_{self.split}"


@dataclass
class EvalOutcome:
    """What :func:`run_evaluation` returns."""

    output: Path
    episodes: int
    newly_run: int
    metrics: dict[str, Any] | None
    """metrics.json content; ``None`` keys are absent for a split without ground truth."""


def _write_json_atomic(path: Path, data: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def _identity(cfg: EvalConfig) -> dict:
    return {name: to_dict(getattr(cfg, name)) for name in IDENTITY_FIELDS}


def _check_resume_identity(output: Path, cfg: EvalConfig) -> None:
    run_file = output / RUN_FILE
    if not run_file.is_file():
        return
    try:
        stored = json.loads(run_file.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{run_file}: not valid JSON ({exc}); delete the output folder or choose another --output") from None
    mine = _identity(cfg)
    theirs = {k: stored.get(k) for k in IDENTITY_FIELDS}
    diffs = [k for k in IDENTITY_FIELDS if mine[k] != theirs[k]]
    if diffs:
        details = ", ".join(f"{k}: folder has {theirs[k]!r}, this run has {mine[k]!r}" for k in diffs)
        raise ConfigError(
            f"output {output} holds a different run ({details}); refusing to mix results. "
            "Choose another --output or delete the folder."
        )


def read_results(path: Path, known_ids: set[str] | None = None) -> dict[str, dict]:
    """Finished episodes of ``results.jsonl`` keyed by ``instr_id``.

    A last line cut short by a kill is removed from the file (its episode will be rerun); a
    broken line anywhere else, or an ``instr_id`` outside ``known_ids``, raises ValueError.
    """
    if not path.is_file():
        return {}
    raw = path.read_bytes()
    *complete, remainder = raw.split(b"\n")
    done: dict[str, dict] = {}
    keep = 0  # bytes of the file that hold good records

    def parse(line: bytes, n: int) -> dict | None:
        try:
            record = json.loads(line)
        except ValueError:
            return None
        if not isinstance(record, dict) or "instr_id" not in record:
            return None
        if known_ids is not None and record["instr_id"] not in known_ids:
            raise ValueError(f"{path}: line {n}: instr_id {record['instr_id']!r} is not an episode of this split")
        return record

    for n, line in enumerate(complete, start=1):
        if not line.strip():
            keep += len(line) + 1
            continue
        record = parse(line, n)
        if record is None:
            if n == len(complete) and not remainder.strip():
                break  # cut short right at its newline: treat like a truncated tail
            raise ValueError(f"{path}: line {n} is not a valid result record; delete the folder to rerun")
        done.setdefault(record["instr_id"], record)
        keep += len(line) + 1
    else:
        if remainder.strip():
            record = parse(remainder, len(complete) + 1)
            if record is not None:
                done.setdefault(record["instr_id"], record)
                keep += len(remainder)
    if keep < len(raw) or (keep and not raw[:keep].endswith(b"\n")):
        with path.open("r+b") as fh:
            fh.truncate(keep)
            if keep and not raw[:keep].endswith(b"\n"):
                fh.seek(keep)
                fh.write(b"\n")
    return done


def _summary_table(metrics: dict[str, Any]) -> str:
    cols = [("TL", "lengths"), ("NE", "nav_error"), ("OSR", "oracle_sr"), ("SR", "sr"), ("SPL", "spl"),
            ("nDTW", "nDTW"), ("SDTW", "SDTW"), ("CLS", "CLS"), ("steps", "action_steps")]
    header = f"agent {metrics['agent']} | split {metrics['split']} | episodes {metrics['episodes']}"
    if "sr" not in metrics:
        return header + "\n(no ground truth in this split: submission file written, no metrics)"
    names = " ".join(f"{name:>7}" for name, _ in cols)
    values = " ".join(f"{metrics[key]:7.2f}" for _, key in cols)
    off = metrics["official"]
    official = (f"official: SR {off['success_rate']:.4f}  OSR {off['oracle_rate']:.4f}  SPL {off['spl']:.4f}  "
                f"NE {off['nav_error']:.3f}  TL {off['length']:.3f}")
    return "\n".join([header, names, values, official])


def run_evaluation(cfg: EvalConfig, stream=None) -> EvalOutcome:
    """Run (or resume) ``cfg`` and write the output folder; prints the summary to ``stream``."""
    from tqdm import tqdm

    from .agents import build_agent
    from .env import R2RBatchEnv
    from .metrics import aggregate, aggregate_official, official_episode_metrics
    from .submission import validate_submission

    stream = stream if stream is not None else sys.stdout
    data_dir = cfg.resolved_data_dir()
    output = cfg.resolved_output()
    if output.exists() and not output.is_dir():
        raise ConfigError(f"output: {output} exists and is not a folder")
    _check_resume_identity(output, cfg)
    env = R2RBatchEnv(data_dir, cfg.split, batch_size=cfg.batch_size)
    items = env.data if cfg.max_episodes is None else env.data[:cfg.max_episodes]
    agent = build_agent(cfg.agent, cfg, env)
    # An agent with a compatibility profile (TagaVLM: compat + every switch) reports it resolved.
    report = getattr(agent, "fidelity_report", None)
    fidelity = report() if callable(report) else None

    output.mkdir(parents=True, exist_ok=True)
    record = to_dict(cfg)
    if fidelity is not None:
        record["fidelity"] = fidelity
    record["data_dir"] = str(data_dir)
    record["output"] = str(output)
    _write_json_atomic(output / RUN_FILE, record)

    results_path = output / RESULTS_FILE
    done = read_results(results_path, set(env.by_instr_id))
    todo = [item for item in items if item["instr_id"] not in done]
    has_gt = all(item["instr_id"] in env.gt_trajs for item in items)

    with results_path.open("a", encoding="utf-8") as fh, \
            tqdm(total=len(items), initial=len(items) - len(todo), disable=not cfg.progress,
                 desc=f"{cfg.agent} {cfg.split}", unit="ep", file=sys.stderr) as bar:

        def on_result(result) -> None:
            line = result.to_json()
            if result.instr_id in env.gt_trajs:
                scan, gt_path = env.gt_trajs[result.instr_id]
                graph = env.connectivity.graph(scan)
                line["metrics"] = env.eval_item(result.instr_id, result.trajectory)
                line["official"] = official_episode_metrics(graph.shortest_distances, graph.is_edge,
                                                            result.submission, gt_path)
            fh.write(json.dumps(line) + "\n")
            fh.flush()
            done[result.instr_id] = line
            bar.update(1)

        from .runner import run_episodes

        run_episodes(env, agent, todo, cfg.max_decisions, on_result)

    ordered = [done[item["instr_id"]] for item in items]
    submission = [{"instr_id": r["instr_id"], "trajectory": r["submission"]} for r in ordered]
    validate_submission(submission, env.data, env.connectivity, require_all=cfg.max_episodes is None)
    _write_json_atomic(output / SUBMISSION_FILE.format(split=cfg.split), submission)

    metrics: dict[str, Any] = {"agent": cfg.agent, "split": cfg.split, "episodes": len(ordered)}
    if has_gt and ordered:
        metrics.update(aggregate([r["metrics"] for r in ordered]))
        metrics["official"] = aggregate_official([r["official"] for r in ordered])
    if fidelity is not None:
        metrics["fidelity"] = fidelity
    _write_json_atomic(output / METRICS_FILE, metrics)
    print(_summary_table(metrics), file=stream)
    return EvalOutcome(output=output, episodes=len(ordered), newly_run=len(todo),
                       metrics=metrics if has_gt else None)


def config_from_args(args: argparse.Namespace) -> EvalConfig:
    """File, then the explicit flags, then ``--set`` overrides (later wins)."""
    base: dict[str, Any] = {}
    for flag, key in (("agent", "agent"), ("split", "split"), ("data_dir", "data_dir"), ("output", "output")):
        value = getattr(args, flag, None)
        if value is not None:
            base[key] = value
    if getattr(args, "no_progress", False):
        base["progress"] = False
    return load_config(EvalConfig, args.config, list(args.set or []), base=base)


def _run_command(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    run_evaluation(cfg)
    return 0


def add_parser(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm eval``."""
    parser = subparsers.add_parser(
        "eval", help="evaluate an agent on an R2R split (built-in harness)",
        description=__doc__.split("\n\n")[0],
        epilog="Config fields: " + ", ".join(f.name for f in dataclasses.fields(EvalConfig)),
    )
    parser.add_argument("--config", type=Path, help="YAML file mapped onto EvalConfig")
    parser.add_argument("--set", action="append", metavar="KEY=VALUE",
                        help="override a config field (repeatable), e.g. --set batch_size=16")
    parser.add_argument("--agent", help="agent name (overrides the config)")
    parser.add_argument("--split", help="split name, e.g. val_unseen")
    parser.add_argument("--data-dir", dest="data_dir", help="folder with r2r/ and connectivity/")
    parser.add_argument("--output", help="output folder (reuse it to resume)")
    parser.add_argument("--no-progress", dest="no_progress", action="store_true", help="hide the progress bar")
    parser.set_defaults(func=_run_command)
    return parser
