"""`gassidy config`: resolve a config (inheritance + overrides), validate it, print it."""
from __future__ import annotations

import sys
from pathlib import Path

import yaml

from app.commands.config_args import add_config_args, config_from_args
from gassidy_core.config import config_to_dict, save_config


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "config", help="print the resolved, validated config (file + --set overrides)",
        description="Resolve inherit_from chains and --set overrides, validate every key and range, "
                    "and print the result as YAML (or write it with --out).",
    )
    add_config_args(p)
    p.add_argument("--out", type=Path, help="write the resolved config to this YAML file")
    p.set_defaults(func=run)


def run(args) -> int:
    cfg = config_from_args(args)
    if args.out:
        save_config(cfg, args.out)
        print(f"wrote {args.out}")
    else:
        yaml.safe_dump(config_to_dict(cfg), sys.stdout, sort_keys=False)
    return 0
