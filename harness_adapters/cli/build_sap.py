"""The ``tagavlm build-sap`` subcommand (registered by ``harness_adapters.cli``).

    tagavlm build-sap --data-dir $DATA --split train --output data/sap/r2r_train
    tagavlm build-sap --data-dir $DATA --dataset reverie --split train --output data/sap/reverie_train
    tagavlm build-sap --data-dir $DATA --split train \\
        --aug data/hm3d/R2R_scalevln_aug.json --aug-connectivity data/hm3d/connectivity --output data/sap/stage1

Cuts ground-truth paths into single-step action prediction samples
(:mod:`harness_adapters.builtin.sap_builder`); ``tagavlm train`` (:mod:`harness_adapters.cli.train`)
trains on them.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Callable

from tagavlm_plugin.config_utils import ConfigError


def add_build_sap_command(subparsers: argparse._SubParsersAction) -> argparse.ArgumentParser:
    """Register ``tagavlm build-sap``; the parser's ``func`` runs it and returns the exit code."""
    parser = subparsers.add_parser(
        "build-sap",
        help="cut ground-truth paths (R2R, R4R, REVERIE) into single-step action prediction samples",
        description="Replay every instruction's ground-truth path through the agent's topological map "
                    "and write one SAP sample per step (JSON lines + manifest.json); on REVERIE also one "
                    "grounding sample per instruction whose target is visible from the path's last "
                    "viewpoint. Resumable: rerun the same command to finish an interrupted build.",
    )
    parser.add_argument("--data-dir", required=True, type=Path,
                        help="folder with the dataset's folder (r2r/, r4r/, reverie/) and connectivity/")
    parser.add_argument("--dataset", default=None,
                        help="dataset of the --split files: r2r (default), r4r, reverie (any registered one)")
    parser.add_argument("--split", action="append", default=None, dest="splits",
                        help="split of --dataset to include (repeatable; default: train)")
    parser.add_argument("--aug", action="append", default=[], type=Path, metavar="FILE",
                        help="augmentation annotations in R2R format (repeatable, paired with --aug-connectivity)")
    parser.add_argument("--aug-connectivity", action="append", default=[], type=Path, metavar="DIR",
                        help="connectivity folder of the matching --aug file")
    parser.add_argument("--max-instructions", type=int, default=None,
                        help="build only the first N instructions (quick looks)")
    parser.add_argument("--output", required=True, type=Path, help="output folder")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.set_defaults(func=run_build_sap_command)
    return parser


def run_build_sap_command(args: argparse.Namespace) -> int:
    from harness_adapters.builtin.sap_builder import (
        SapBuildConfig,
        augmentation_source,
        build_sap,
        dataset_split_source,
    )

    # Errors go to the CLI's single handler (tagavlm build-sap: error: ..., exit 2).
    if len(args.aug) != len(args.aug_connectivity):
        raise ConfigError(f"{len(args.aug)} --aug file(s) but {len(args.aug_connectivity)} --aug-connectivity "
                          "folder(s); give one folder per file")
    sources = [dataset_split_source(args.data_dir, split, args.dataset) for split in (args.splits or ["train"])]
    sources += [augmentation_source(file, conn, f"aug_{i}_{Path(file).stem}")
                for i, (file, conn) in enumerate(zip(args.aug, args.aug_connectivity))]
    config = SapBuildConfig(sources=tuple(sources), max_instructions=args.max_instructions)
    bar = None
    progress: Callable[[int, int], None] | None = None
    if not args.no_progress:
        from tqdm import tqdm

        def progress(done: int, total: int) -> None:
            nonlocal bar
            if bar is None:
                bar = tqdm(total=total, initial=done - 1, unit="instr", desc="build-sap")
            bar.update(1)
    try:
        report = build_sap(config, args.output, progress=progress)
    finally:
        if bar is not None:
            bar.close()
    print(f"{report.samples} SAP samples ({report.stop_samples} stop) from {report.instructions} instructions "
          f"({report.resumed_instructions} already built) in {report.seconds:.1f} s -> {args.output}")
    if config.grounding:
        print(f"{report.navigation_samples} navigation + {report.grounding_samples} grounding samples "
              f"(up to {report.max_objects} objects); {report.grounding_skipped} instructions without a grounding "
              "sample: their target is not visible from the last viewpoint")
    return 0
