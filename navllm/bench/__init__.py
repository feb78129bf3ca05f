"""Benchmarks: `python -m navllm.bench <name> [args]` runs navllm.bench.<name>.main(argv)."""
from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Callable


def add_cache_dir_argument(parser) -> None:
    parser.add_argument("--cache-dir", default=None, help="scratch dir for the stage cache and MLflow store "
                        "(default: a temporary dir; pass one to reuse the built stages across runs)")


def run_in_cache_dir(args, run: Callable[[object], dict]) -> int:
    """`run(args)` with `args.cache_dir` made absolute (a temporary dir when none was given),
    its result printed as one JSON line."""
    if args.cache_dir is None:
        with tempfile.TemporaryDirectory() as tmp:
            args.cache_dir = tmp
            result = run(args)
    else:
        Path(args.cache_dir).mkdir(parents=True, exist_ok=True)
        args.cache_dir = str(Path(args.cache_dir).resolve())
        result = run(args)
    print(json.dumps(result))
    return 0
