"""Parameter grids for `gassidy sweep` and the sweep's tables.

    axes = [parse_axis("theta=0.99,0.999"), parse_axis("tracking.coarse_iters=20,40")]
    check_keys(axes)          # unknown key: one ConfigError, before any run
    expand(axes)              # 4 points, the cartesian product, first axis slowest

A grid key is a config key ``section.key`` (what ``--set`` takes) or one of
:data:`ALIASES`. Values are passed to the run as ``--set key=value`` (parsed as YAML by
the config loader, which also validates them: a bad value fails that point only).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

from app.bench.report import fmt_number, write_json_and_markdown
from gassidy_core.errors import ConfigError

__all__ = ["ALIASES", "GridAxis", "parse_axis", "check_keys", "expand", "point_label", "point_row",
           "write_sweep", "render_sweep_markdown", "SCHEMA"]

SCHEMA = "gassidy-sweep/1"
ALIASES = {"theta": "dynamics.theta", "lambda_lo": "loss.lambda_lo", "lambda_up": "loss.lambda_up"}


@dataclass(frozen=True)
class GridAxis:
    key: str                    # the full config key, aliases resolved
    values: tuple[str, ...]
    given_as: str = ""          # the key as the user wrote it


def parse_axis(text: str) -> GridAxis:
    """``key=v1,v2,...`` -> GridAxis; ConfigError naming the argument when malformed."""
    key, sep, raw = str(text).partition("=")
    key = key.strip()
    values = tuple(v.strip() for v in raw.split(",")) if sep else ()
    if not sep or not key or not values or any(v == "" for v in values):
        raise ConfigError(f"--grid {text!r} must look like key=v1,v2,... (e.g. theta=0.99,0.999 or "
                          "tracking.coarse_iters=20,40), with no empty value")
    full = ALIASES.get(key, key)
    if len(set(values)) != len(values):
        raise ConfigError(f"--grid {text!r} repeats a value")
    return GridAxis(full, values, key)


def check_keys(axes: Sequence[GridAxis]) -> None:
    """Every axis names a config key, and none twice."""
    import difflib

    from gassidy_core.config import config_to_dict, load_config

    known = config_to_dict(load_config())
    seen: set[str] = set()
    for ax in axes:
        section, _, name = ax.key.partition(".")
        if ax.key in seen:
            raise ConfigError(f"--grid key {ax.key!r} is given twice; put all its values in one --grid")
        seen.add(ax.key)
        if section not in known or name not in known[section]:
            if section in known:
                close = difflib.get_close_matches(name, list(known[section]), n=1)
                hint = f" (did you mean '{section}.{close[0]}'?)" if close else ""
                raise ConfigError(f"--grid key {ax.given_as or ax.key!r} is not a config key{hint}; valid keys of "
                                  f"'{section}': {', '.join(known[section])}")
            raise ConfigError(f"--grid key {ax.given_as or ax.key!r} is not a config key (section.key, or one of "
                              f"the aliases {', '.join(ALIASES)}); sections: {', '.join(known)}")


def expand(axes: Sequence[GridAxis]) -> list[tuple[tuple[str, str], ...]]:
    """The cartesian product of the axes: each point a tuple of (key, value), axes in the
    order given, the first varying slowest. No axes: one point with no change."""
    return [tuple(zip((a.key for a in axes), combo)) for combo in itertools.product(*(a.values for a in axes))]


def point_label(point: Sequence[tuple[str, str]]) -> str:
    return ", ".join(f"{k}={v}" for k, v in point) or "(config as given)"


def point_row(sequence: str, point: Sequence[tuple[str, str]], result, base: Path) -> dict[str, Any]:
    """One sweep.json row: the point, its run, and the headline numbers of its metrics.json."""
    m = result.metrics or {}
    traj, dec, speed = m.get("trajectory") or {}, m.get("decisions") or {}, m.get("speed") or {}
    try:
        out_dir = str(Path(result.spec.out_dir).resolve().relative_to(base.resolve()))
    except ValueError:
        out_dir = result.spec.out_dir
    return {
        "sequence": sequence,
        "point": {k: v for k, v in point},
        "command": result.spec.command_line(),
        "out_dir": out_dir,
        "ok": result.ok,
        "error": result.error,
        "returncode": result.returncode,
        "wall_s": result.wall_s,
        "frames": m.get("frames"),
        "ate_rmse_cm": traj.get("ate_rmse_cm"),
        "ate_std_cm": traj.get("ate_std_cm"),
        "precision": dec.get("precision"),
        "recall": dec.get("recall"),
        "fps": speed.get("fps"),
    }


def render_sweep_markdown(doc: Mapping[str, Any]) -> str:
    keys = [a["key"] for a in doc["grid"]]
    lines = ["# Gassidy parameter sweep", "", "Reproduce with:", "", "```", doc["command"], "```", "",
             f"- engine: {doc['engine']}" + (f" at {doc['address']}" if doc.get("address") else "")
             + f"; runs at a time: {doc.get('jobs') or 'Ray decides'}; threads per run: "
               f"{doc.get('threads_per_run') or 'torch default'}",
             f"- machine: {doc['machine'].get('cpu')}, {doc['machine'].get('usable_cores')} cores, "
             f"torch {doc['machine'].get('torch')}; git `{doc['git'].get('commit')}`"
             + (" (dirty)" if doc["git"].get("dirty") else ""),
             f"- every point: {', '.join(f'`--set {o}`' for o in doc['overrides']) or 'no extra overrides'}"
             + (f", `--frames {doc['frames']}`" if doc.get("frames") else "")
             + (", `--baseline`" if doc.get("baseline") else ""),
             f"- {sum(p['ok'] for p in doc['points'])} of {len(doc['points'])} points finished; "
             f"total wall time {doc['total_wall_s']:.0f} s", ""]
    for seq in dict.fromkeys(p["sequence"] for p in doc["points"]):
        lines += [f"## `{seq}`", "", "| " + " | ".join([*keys, "ATE RMSE cm", "ATE Std cm", "precision", "recall",
                                                        "fps", "status"]) + " |",
                  "|" + "---:|" * (len(keys) + 5) + "---|"]
        for p in doc["points"]:
            if p["sequence"] != seq:
                continue
            status = "ok" if p["ok"] else f"failed: {p['error']}"
            lines.append("| " + " | ".join([*(str(p["point"].get(k, "")) for k in keys), fmt_number(p["ate_rmse_cm"]),
                                             fmt_number(p["ate_std_cm"]), fmt_number(p["precision"]), fmt_number(p["recall"]),
                                             fmt_number(p["fps"], 3), status.replace("|", "\\|")]) + " |")
        lines.append("")
    lines += ["Each point is one `gassidy run` (its command in sweep.json, its outputs under `points/`); ATE in cm "
              "after SE(3) Umeyama alignment, precision / recall of the exclusions against ground-truth motion "
              "labels where the sequence has them.", ""]
    return "\n".join(lines)


def write_sweep(doc: Mapping[str, Any], out_dir: str | Path) -> tuple[Path, Path]:
    return write_json_and_markdown(doc, out_dir, "sweep", render_sweep_markdown)
