"""The `--config FILE` / `--set section.key=value` arguments every pipeline command shares."""
from __future__ import annotations

import argparse

from gassidy_core.config import GassidyConfig, load_config


def add_config_args(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE",
        help="YAML config (a path, or a name in configs/: base, tum, bonn, synthetic); default: base",
    )
    parser.add_argument(
        "--set", dest="overrides", metavar="KEY=VALUE", action="append", default=[],
        help="override one config key, e.g. --set tracking.coarse_iters=40 (repeatable)",
    )


def config_from_args(args: argparse.Namespace) -> GassidyConfig:
    """The validated config; raises ConfigError naming the key, file or override."""
    return load_config(args.config, args.overrides)
