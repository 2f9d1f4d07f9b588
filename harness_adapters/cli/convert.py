"""The ``tagavlm convert`` subcommand: write any supported checkpoint in TagaVLM's own format.

    tagavlm convert SRC DST [--dtype bfloat16] [--star-init zero|normal] [--full-vision-layers N]
                         [--vision-num-heads N] [--allow-unexpected] [--no-progress]

SRC is a folder holding the authors' TagaVLM / LLaVA-NeXT ``llava_qwen`` checkpoint, a
LLaVA-OneVision base in the same layout, a transformers ``LlavaOnevisionForConditionalGeneration``
checkpoint, or one of ours; DST (new or empty) receives ``config.json``, safetensors shards and the
tokenizer, loadable with ``TagaVLMForConditionalGeneration.from_pretrained(DST)``. A DST that is not
empty, is a file or cannot be written is refused before SRC is read; so are tensors holding NaN/inf
or integers where the model has floats.
"""
from __future__ import annotations

import argparse

DTYPES = ("float32", "bfloat16", "float16")


def add_convert_command(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "convert",
        help="convert a llava_qwen / LLaVA-OneVision / TagaVLM checkpoint to TagaVLM's format",
        description=__doc__.split("\n\n")[2] if __doc__ else None,
    )
    parser.add_argument("src", help="checkpoint folder to read")
    parser.add_argument("dst", help="new or empty folder to write")
    parser.add_argument("--dtype", choices=DTYPES, default=None, help="cast the weights (default: keep float32)")
    parser.add_argument(
        "--star-init", choices=("zero", "normal"), default=None, help="init of STAR weights the source lacks"
    )
    parser.add_argument(
        "--full-vision-layers",
        type=int,
        default=None,
        help="depth of the published SigLIP tower when it is not so400m (llava_qwen sources only)",
    )
    parser.add_argument(
        "--vision-num-heads",
        type=int,
        default=None,
        help="SigLIP attention heads when the tower is not a published width (llava_qwen sources only)",
    )
    parser.add_argument("--max-shard-size", default="5GB", help="safetensors shard size (default 5GB)")
    parser.add_argument(
        "--allow-unexpected", action="store_true", help="warn about unknown source tensors instead of failing"
    )
    parser.add_argument("--no-progress", action="store_true",
                        help="no progress bar over the tensors (it is shown only on a terminal anyway)")
    parser.set_defaults(func=run_convert)


def run_convert(args: argparse.Namespace) -> int:
    from pathlib import Path

    from tagavlm_plugin.config_utils import ConfigError
    from tagavlm_plugin.errors import missing_path_message

    if not Path(args.src).is_dir():  # said at once, before the seconds of torch / transformers imports
        raise ConfigError(missing_path_message("SRC", args.src, "folder not found"))
    import torch

    from tagavlm_plugin.checkpoints import convert_checkpoint

    layout = convert_checkpoint(
        args.src,
        args.dst,
        max_shard_size=args.max_shard_size,
        torch_dtype=getattr(torch, args.dtype) if args.dtype else None,
        star_init=args.star_init,
        full_vision_layers=args.full_vision_layers,
        vision_overrides={"num_attention_heads": args.vision_num_heads} if args.vision_num_heads else None,
        allow_unexpected=args.allow_unexpected,
        progress=not args.no_progress,
    )
    print(f"converted {layout.value} checkpoint {args.src} -> {args.dst}")
    return 0
