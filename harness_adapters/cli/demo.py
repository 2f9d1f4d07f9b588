"""The ``tagavlm demo``, ``plot``, ``decisions`` and ``outcomes`` subcommands (registered by ``harness_adapters.cli``).

    tagavlm demo [--config eval_configs/demo.yaml] [--set key=value ...] [--cache DIR] [--output DIR] [--retrain]
    tagavlm plot --results RUN/results.jsonl --data-dir DIR --output OUT [--episodes N|all] [--split S]
    tagavlm decisions --checkpoint CKPT --data-dir DIR [--split S] [--samples N] [--output F]
    tagavlm outcomes --results RUN/results.jsonl [--results ...] --data-dir DIR [--output F]

``demo`` runs the embedded end-to-end demo (synthetic world → SAP samples → tiny TagaVLM training
→ evaluation next to the baselines → report folder); ``plot`` draws the top-down episode maps
of any results file written by the built-in harness, real R2R included.

Bad input raises a ``ConfigError`` (or another user error): ``harness_adapters.cli.main`` prints it
as one ``tagavlm <cmd>: error: ...`` line with exit 2. Long loops show a progress bar on stderr when
it is a terminal (``--no-progress`` hides it).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from harness_adapters.analysis.decisions import DEFAULT_MODES, MODES
from tagavlm_plugin.config_utils import ConfigError, check_output_folder
from tagavlm_plugin.errors import raised_deliberately

DEFAULT_PLOT_EPISODES = 5
"""``tagavlm plot`` draws this many maps unless told otherwise: one takes about a second (50 took 47 s)."""
ALL_EPISODES = "all"


def _episode_count(text: str) -> int | None:
    """``--episodes``: a positive count, or ``all`` (None: every episode)."""
    if text.strip().lower() == ALL_EPISODES:
        return None
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or '{ALL_EPISODES}', got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1 or '{ALL_EPISODES}', got {value}")
    return value


def add_plot_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm plot``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "plot",
        help="top-down episode maps for a results file of the built-in harness",
        description="Draw one PNG per episode: navigation graph, ground truth, the agent's path with "
                    "backtracking marked, start, goal and where the agent stopped.",
    )
    parser.add_argument("--results", required=True, type=Path, help="per-episode results (JSON lines)")
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with r2r/ (annotations, for the ground truth) and connectivity/")
    parser.add_argument("--output", required=True, type=Path, help="folder for the PNG files")
    parser.add_argument("--episodes", type=_episode_count, default=DEFAULT_PLOT_EPISODES, metavar="N|all",
                        help=f"plot the first N episodes, or '{ALL_EPISODES}' (default: {DEFAULT_PLOT_EPISODES})")
    parser.add_argument("--split", default=None,
                        help="annotation split of the episodes (default: search every R2R_*.json)")
    parser.add_argument("--instr-id", action="append", default=None, dest="instr_ids",
                        help="plot this episode (repeatable); overrides --episodes")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_plot_command)
    return parser


def _missing_field(exc: KeyError, path: Path) -> Exception:
    """A record of a results file without a field the command needs (``record["path"]``); a KeyError
    raised on purpose (its message names the episode) is passed on as it is."""
    if raised_deliberately(exc):
        return exc
    return ConfigError(f"{path}: a record has no field {exc.args[0]!r}" if exc.args else f"{path}: {exc}")


def run_plot_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.plotting import plot_results

    check_output_folder(args.output, "--output")
    try:
        written = plot_results(args.results, args.data_dir, args.output, episodes=args.episodes,
                               split=args.split, instr_ids=args.instr_ids, progress=not args.no_progress)
    except KeyError as exc:
        raise _missing_field(exc, args.results) from None
    capped = args.instr_ids is None and args.episodes is not None and len(written) == args.episodes
    hint = f" (the first {args.episodes}; --episodes {ALL_EPISODES} draws every episode)" if capped else ""
    print(f"wrote {len(written)} episode map(s) to {args.output}{hint}")
    return 0


def add_demo_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm demo``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "demo",
        help="embedded end-to-end demo on a synthetic house world (what `make demo` runs)",
        description="Generate the synthetic world, build SAP samples, train the tiny TagaVLM and its "
                    "no-STAR ablation, evaluate them next to the random/stop/shortest baselines on "
                    "synthetic val_unseen, print one table and write a report folder. Everything is "
                    "cached (keyed on the config hash), so a second run only evaluates.",
    )
    parser.add_argument("--config", type=Path, default=None,
                        help="demo YAML (default: the built-in preset, the same values as eval_configs/demo.yaml)")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                        help="override a config field, e.g. --set train.max_steps=50 (repeatable)")
    parser.add_argument("--cache", type=Path, default=None,
                        help="cache folder for the world, samples and checkpoints "
                             "(default: $TAGAVLM_CACHE or .cache/demo)")
    parser.add_argument("--output", type=Path, default=None,
                        help="output folder: evaluation runs in runs/, the report in report/ (default: runs/demo)")
    parser.add_argument("--retrain", action="store_true", help="ignore cached checkpoints and train again")
    parser.set_defaults(func=run_demo_command)
    return parser


def run_demo_command(args: argparse.Namespace) -> int:
    from harness_adapters.demo.pipeline import load_demo_config, run_demo, weights_build, weights_build_line

    config = load_demo_config(args.config, args.overrides, cache_dir=args.cache, output_dir=args.output)
    result = run_demo(config, retrain=args.retrain)
    print()
    print(result.table_markdown)
    print()
    print(weights_build_line(weights_build(config)))
    print(f"report: {result.report.html}")
    return 0


def _write_json_report(path: Path, payload: object) -> None:
    """Write a command's report as indented JSON (parent folders created) and say where."""
    import json

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {path}")


def add_decisions_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm decisions``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "decisions",
        help="teacher-forced decision accuracy of a checkpoint (with images, blanked images, zero distances, "
             "no instruction)",
        description="Score every valid answer of SAP samples of a split with the checkpoint (what the agent's "
                    "constrained decoding compares) and report how often the best one is the label, per "
                    "decision kind and input mode. Much less noisy than a closed-loop success rate.",
    )
    parser.add_argument("--checkpoint", required=True, type=Path, help="a checkpoint folder in our HF format")
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with r2r/ and connectivity/ (a synthetic world also gives its images and rooms)")
    parser.add_argument("--split", default="val_unseen", help="annotation split (default: val_unseen)")
    parser.add_argument("--samples", type=int, default=300, help="decisions to score (default: 300)")
    parser.add_argument("--max-instructions", type=int, default=150,
                        help="instructions of the split cut into SAP samples first (default: 150)")
    parser.add_argument("--modes", default=",".join(DEFAULT_MODES),
                        help=f"comma-separated subset of {','.join(MODES)} (default: {','.join(DEFAULT_MODES)})")
    parser.add_argument("--image-store-kind", default=None, help="image store kind (not needed for a synthetic world)")
    parser.add_argument("--image-store-path", type=Path, default=None, help="image store path")
    parser.add_argument("--views-path", type=Path, default=None, help="discrete views of a skybox store")
    parser.add_argument("--config", type=Path, default=None,
                        help="demo YAML whose prompt section the checkpoint was trained with "
                             "(default: the demo preset)")
    parser.add_argument("--set", action="append", default=[], dest="overrides", metavar="KEY=VALUE",
                        help="override a field of that config, e.g. --set prompt.layout=images_first")
    parser.add_argument("--output", type=Path, default=None, help="also write the report as JSON here")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample draw")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_decisions_command)
    return parser


def run_decisions_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.decisions import check_modes, probe_checkpoint
    from harness_adapters.demo.pipeline import load_demo_config
    from tagavlm_plugin.image_stores import ImageStoreConfig

    if args.samples < 1 or args.max_instructions < 1:
        raise ConfigError("--samples and --max-instructions must be >= 1")
    if not (args.checkpoint / "config.json").is_file():
        raise ConfigError(f"no checkpoint (config.json) in {args.checkpoint}")
    try:
        modes = check_modes(m.strip() for m in args.modes.split(",") if m.strip())
    except ValueError as exc:
        raise ConfigError(f"--{exc}") from None
    if args.output is not None:
        check_output_folder(args.output.parent, "--output")
    cfg = load_demo_config(args.config, args.overrides)
    if args.image_store_kind is not None:
        store = ImageStoreConfig(kind=args.image_store_kind, path=args.image_store_path, views_path=args.views_path,
                                 cache_size=4096)
    elif (args.data_dir / "world.json").is_file():
        from harness_adapters.synthetic.world import load_world

        store = load_world(args.data_dir).image_store_config(cache_size=4096)
    else:
        raise ConfigError(f"{args.data_dir} is not a synthetic world; give --image-store-kind and "
                          "--image-store-path")
    report = probe_checkpoint(args.checkpoint, args.data_dir, args.split, store, cfg.prompt,
                              max_instructions=args.max_instructions, max_samples=args.samples, modes=modes,
                              seed=args.seed, progress=not args.no_progress)
    print(report.markdown())
    if args.output is not None:
        _write_json_report(args.output, report.to_json())
    return 0


def add_outcomes_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm outcomes``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "outcomes",
        help="where closed-loop episodes go wrong (first move, ground-truth moves followed, goal room reached)",
        description="Read results files of the built-in harness next to the ground truth and count how far each "
                    "agent followed the ground-truth path, how it stopped and, for the failures, whether it "
                    "reached the goal's room (synthetic worlds). One column per results file.",
    )
    parser.add_argument("--results", required=True, type=Path, action="append", dest="results",
                        help="per-episode results (JSON lines); repeat to compare agents side by side")
    parser.add_argument("--name", action="append", default=None, dest="names",
                        help="column name per --results (default: the results file's folder name)")
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with r2r/ and connectivity/ (a synthetic world adds the room rows)")
    parser.add_argument("--split", default=None, help="annotation split of the episodes (default: search all)")
    parser.add_argument("--output", type=Path, default=None, help="also write the counts as JSON here")
    parser.set_defaults(func=run_outcomes_command)
    return parser


def run_outcomes_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.outcomes import episode_outcomes, markdown

    names = args.names or [path.parent.name or str(path) for path in args.results]
    if len(names) != len(args.results):
        raise ConfigError(f"{len(names)} --name for {len(args.results)} --results")
    if args.output is not None:
        check_output_folder(args.output.parent, "--output")
    reports = []
    for name, path in zip(names, args.results):
        try:
            reports.append((name, episode_outcomes(path, args.data_dir, split=args.split)))
        except KeyError as exc:
            raise _missing_field(exc, path) from None
    print(markdown(reports))
    if args.output is not None:
        _write_json_report(args.output, {name: rep.to_json() for name, rep in reports})
    return 0
