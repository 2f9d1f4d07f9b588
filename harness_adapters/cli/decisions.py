"""The ``tagavlm decisions`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm decisions --checkpoint CKPT --data-dir DIR [--split S] [--samples N] [--output F]
                      [--device cpu|cuda[:N]] [--dtype float32|bfloat16|float16]

Teacher-forced decision accuracy of a checkpoint (:mod:`harness_adapters.analysis.decisions`),
scored by the agent's own answer scorer (``tagavlm_plugin.decoding.AnswerScorer``) with the model
on ``--device`` in ``--dtype``. Long loops show a progress bar on stderr when it is a terminal
(``--no-progress`` hides it).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from harness_adapters.analysis.decisions import DEFAULT_MODES, MODES
from harness_adapters.cli.common import write_json_report
from tagavlm_plugin.config_utils import ConfigError, check_output_folder

DTYPES = ("float32", "bfloat16", "float16")
"""``--dtype`` choices: the agent's ``TORCH_DTYPES`` (checked equal in the tests; torch is not imported
for ``tagavlm --help``)."""


def check_device(text: str) -> str:
    """``--device`` as a torch device the machine has: a ConfigError (one line) for a malformed name or
    an accelerator that is absent, before any checkpoint is read."""
    import torch

    try:
        device = torch.device(text)
    except (RuntimeError, TypeError) as exc:
        raise ConfigError(f"--device: {text!r} is not a torch device ({exc})") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ConfigError(f"--device {text}: CUDA is not available on this machine (use --device cpu)")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ConfigError(f"--device {text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ConfigError(f"--device {text}: MPS is not available on this machine (use --device cpu)")
    elif device.type not in ("cpu", "cuda", "mps"):
        raise ConfigError(f"--device {text}: only cpu, cuda[:N] and mps are supported")
    return str(device)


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
    parser.add_argument("--device", default="cpu",
                        help="torch device of the model: cpu (default), cuda, cuda:N, mps")
    parser.add_argument("--dtype", default="float32", choices=DTYPES,
                        help="dtype of the model's weights and images (default: float32); answers are scored "
                             "in float32 as the agent scores them")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_decisions_command)
    return parser


def run_decisions_command(args: argparse.Namespace) -> int:
    from harness_adapters.analysis.decisions import check_modes, probe_checkpoint
    from harness_adapters.demo.pipeline import load_demo_config
    from tagavlm_plugin.image_stores import ImageStoreConfig

    if args.samples < 1 or args.max_instructions < 1:
        raise ConfigError("--samples and --max-instructions must be >= 1")
    device = check_device(args.device)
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
                              seed=args.seed, progress=not args.no_progress, device=device, dtype=args.dtype)
    print(report.markdown())
    if args.output is not None:
        write_json_report(args.output, report.to_json())
    return 0
