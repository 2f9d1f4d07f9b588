"""The ``tagavlm make-r4r`` subcommand: R4R built from an R2R split by the published procedure.

    tagavlm make-r4r --split val_seen --output data/r4r/R4R_val_seen.json [--data-dir DATA] [--overwrite]
                     [--distance-threshold 3.0]

Every ordered pair of R2R paths of a scan whose end-to-start shortest-path distance on the full graph
is at most 3.0 m becomes one R4R path (``harness_adapters/datasets/r4r.py`` gives the fields). The
split is validated whole first, as ``tagavlm eval`` validates it; the output is written atomically and
an existing file is refused unless ``--overwrite``.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def add_make_r4r_command(subparsers: argparse._SubParsersAction) -> None:
    from harness_adapters.datasets.r4r import JOIN_DISTANCE_M

    parser = subparsers.add_parser(
        "make-r4r",
        help="build R4R (joined R2R paths) from an R2R split",
        description=__doc__.split("\n\n")[2] if __doc__ else None,
    )
    parser.add_argument("--data-dir", dest="data_dir",
                        help="folder with r2r/ and connectivity/ (default: $TAGAVLM_DATA_DIR)")
    parser.add_argument("--split", required=True, help="R2R split to join (train, val_seen, val_unseen)")
    parser.add_argument("--output", required=True, help="the R4R JSON file to write")
    parser.add_argument("--overwrite", action="store_true", help="replace --output when it exists")
    parser.add_argument("--distance-threshold", type=float, default=JOIN_DISTANCE_M,
                        help=f"largest end-to-start distance in metres (default {JOIN_DISTANCE_M}, as published)")
    parser.set_defaults(func=run_make_r4r)


def run_make_r4r(args: argparse.Namespace) -> int:
    from harness_adapters.builtin.evaluate import resolve_data_dir
    from harness_adapters.datasets.r4r import check_output_file, make_r4r, summarize, write_r4r

    data_dir = resolve_data_dir(args.data_dir, field="--data-dir")
    output = Path(args.output)
    check_output_file(output, args.overwrite)
    items = make_r4r(data_dir, args.split, args.distance_threshold)
    if not items:
        raise ValueError(f"split {args.split}: no two paths of a scan are within {args.distance_threshold} m "
                         "end to start; nothing written")
    write_r4r(items, output)
    summary = summarize(items)
    print(f"wrote {output}: {summary.paths} paths, {summary.instructions} instructions "
          f"(from R2R {args.split}; mean length {summary.mean_distance:.2f} m, {summary.mean_steps:.1f} viewpoints)")
    return 0
