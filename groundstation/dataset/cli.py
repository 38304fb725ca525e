"""``flyinghand dataset info|check DIR``."""

from __future__ import annotations

import argparse
import sys

from flyinghand.groundstation.dataset.check import check_dataset, dataset_info
from flyinghand.groundstation.dataset.layout import DatasetError


def run_dataset(args: argparse.Namespace) -> int:
    try:
        if args.dataset == "info":
            info = dataset_info(args.dir)
            width = max(len(k) for k in info)
            for key, value in info.items():
                text = f"{value:.2f}" if isinstance(value, float) else value
                if isinstance(value, list):
                    text = ", ".join(map(str, value)) or "-"
                print(f"{key:<{width}}  {text}")
            return 0
        problems = check_dataset(args.dir)
    except DatasetError as exc:
        print(f"flyinghand dataset: error: {exc}", file=sys.stderr)
        return 2
    for line in problems:
        print(line)
    if problems:
        print(f"{len(problems)} problem(s) in {args.dir}", file=sys.stderr)
        return 1
    info = dataset_info(args.dir)
    print(f"ok: {info['episodes']} episodes, {info['frames']} frames, all files consistent")
    return 0
