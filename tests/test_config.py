"""Config loading: shipped files, inheritance, validation messages, overrides, round-trip."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from gassidy_core.config import (
    CONFIG_DIR,
    GassidyConfig,
    LossConfig,
    apply_overrides,
    config_from_dict,
    config_to_dict,
    field_help,
    load_config,
    save_config,
)
from gassidy_core.errors import ConfigError


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# ---------------------------------------------------------------- shipped files


def test_base_yaml_lists_every_default() -> None:
    # Compare the raw file (not the loaded config, which would fill gaps with defaults):
    # every key must be present and equal to the dataclass default.
    raw = yaml.safe_load((CONFIG_DIR / "base.yaml").read_text())
    raw.pop("inherit_from", None)
    defaults = config_to_dict(GassidyConfig())
    assert raw == defaults
    assert load_config(None) == GassidyConfig()


@pytest.mark.parametrize("name", ["base", "tum", "bonn", "synthetic"])
def test_shipped_configs_load(name: str) -> None:
    cfg = load_config(name)
    assert load_config(CONFIG_DIR / f"{name}.yaml") == cfg
    assert load_config(f"{name}.yaml") == cfg


def test_bonn_inherits_and_overrides() -> None:
    cfg = load_config("bonn")
    assert cfg.mapping.downsample_first == 64
    assert cfg.mapping.downsample_keyframe == load_config("base").mapping.downsample_keyframe   # not set there
    assert cfg.mapping.probation_factor == 64             # follows downsample_first


@pytest.mark.parametrize("name", ["base", "tum", "bonn", "synthetic"])
def test_probation_copies_are_seeded_at_the_first_frames_density(name) -> None:
    """probation_downsample 0 (every shipped config) seeds the probation copies at the
    first frame's density and follows downsample_first when that is changed (at four
    times it, a walker's copies were a sixth of the long run's map); an explicit value
    wins."""
    m = load_config(name).mapping
    assert m.probation_downsample == 0 and m.probation_factor == m.downsample_first
    assert load_config(name, ["mapping.downsample_first=96"]).mapping.probation_factor == 96
    assert load_config(name, ["mapping.probation_downsample=5"]).mapping.probation_factor == 5


def test_bonn_everything_else_from_base() -> None:
    cfg = load_config("bonn")
    # Everything else comes from base.yaml.
    assert cfg.mapping.window_size == 8
    assert cfg.dynamics.theta == 0.999
    assert cfg.tracking == GassidyConfig().tracking


def test_missing_config_lists_shipped() -> None:
    with pytest.raises(ConfigError, match=r"does not exist.*bonn.*tum"):
        load_config("no_such_dataset")


def test_help_texts_exist_for_every_field() -> None:
    for section, values in config_to_dict(GassidyConfig()).items():
        for key in values:
            assert field_help(section, key)


# ---------------------------------------------------------------- inheritance


def test_chained_inheritance_and_recursive_merge(tmp_path: Path) -> None:
    _write(tmp_path / "a.yaml", f"inherit_from: {CONFIG_DIR / 'base.yaml'}\ntracking: {{coarse_iters: 10, fine_max_iters: 5}}\n")
    sub = tmp_path / "sub"
    sub.mkdir()
    _write(sub / "b.yaml", "inherit_from: ../a.yaml\ntracking:\n  coarse_iters: 20\n")
    cfg = load_config(sub / "b.yaml")
    assert cfg.tracking.coarse_iters == 20  # child wins
    assert cfg.tracking.fine_max_iters == 5  # sibling key of the parent kept (recursive merge)
    base = yaml.safe_load((CONFIG_DIR / "base.yaml").read_text())
    assert cfg.tracking.lr_rotation == base["tracking"]["lr_rotation"]  # from base


def test_inheritance_cycle_rejected(tmp_path: Path) -> None:
    _write(tmp_path / "a.yaml", "inherit_from: b.yaml\n")
    _write(tmp_path / "b.yaml", "inherit_from: c.yaml\n")
    _write(tmp_path / "c.yaml", "inherit_from: a.yaml\n")
    with pytest.raises(ConfigError, match=r"cycle: .*a\.yaml -> .*b\.yaml -> .*c\.yaml -> .*a\.yaml"):
        load_config(tmp_path / "a.yaml")


def test_self_inheritance_rejected(tmp_path: Path) -> None:
    _write(tmp_path / "a.yaml", "inherit_from: a.yaml\n")
    with pytest.raises(ConfigError, match="cycle"):
        load_config(tmp_path / "a.yaml")


def test_missing_parent_named(tmp_path: Path) -> None:
    _write(tmp_path / "a.yaml", "inherit_from: gone.yaml\n")
    with pytest.raises(ConfigError, match=r"gone\.yaml does not exist \(inherited from .*a\.yaml\)"):
        load_config(tmp_path / "a.yaml")


def test_invalid_yaml_named(tmp_path: Path) -> None:
    path = _write(tmp_path / "bad.yaml", "tracking: [1, 2\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml is not valid YAML"):
        load_config(path)


# ---------------------------------------------------------------- validation messages


def test_unknown_key_message(tmp_path: Path) -> None:
    path = _write(tmp_path / "tum.yaml", f"inherit_from: {CONFIG_DIR / 'base.yaml'}\ntracking:\n  coarse_iter: 30\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "unknown config key 'tracking.coarse_iter'" in msg
    assert "tum.yaml" in msg
    assert "did you mean 'coarse_iters'" in msg
    assert "valid keys of 'tracking': coarse_iters, fine_max_iters, fine_patience" in msg


def test_a_retired_key_says_it_was_removed_and_why(tmp_path: Path) -> None:
    """An older config (or a run folder's config.yaml) naming the removed Gauss-Newton keys
    learns that they are gone, from which file, and where the figures are."""
    path = _write(tmp_path / "old.yaml", "tracking:\n  fine_solver: gauss_newton\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "'tracking.fine_solver'" in msg and "old.yaml" in msg
    assert "no longer exists" in msg and "docs/experiments.md" in msg
    with pytest.raises(ConfigError, match="tracking.gn_iters.*no longer exists"):
        load_config(overrides=["tracking.gn_iters=5"])
    with pytest.raises(ConfigError, match="tracking.fine_tol.*no longer exists.*tracking.fine_patience"):
        load_config(overrides=["tracking.fine_tol=4e-4"])


def test_unknown_section_message(tmp_path: Path) -> None:
    path = _write(tmp_path / "x.yaml", "trackng:\n  coarse_iters: 30\n")
    with pytest.raises(ConfigError, match=r"unknown config section 'trackng' in .*x\.yaml \(did you mean 'tracking'\?\); valid sections: render, loss"):
        load_config(path)


@pytest.mark.parametrize(
    "key, value, allowed",
    [
        ("dynamics.theta", 1.5, "(0, 1)"),
        ("dynamics.theta", 0, "(0, 1)"),
        ("tracking.coarse_iters", 0, ">= 2"),
        ("tracking.resolution_scale", 0.0, "(0, 1]"),
        ("mapping.opacity_prune", 1.0, "[0, 1)"),
        ("render.near_m", 0.0, "> 0"),
        ("dynamics.gmm_max_components", 3, "[1, 2]"),
    ],
)
def test_out_of_range_message(tmp_path: Path, key: str, value: float, allowed: str) -> None:
    section, name = key.split(".")
    path = _write(tmp_path / "c.yaml", f"{section}:\n  {name}: {value}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert f"'{key}'" in msg and "c.yaml" in msg
    assert f"{value!r} is out of range" in msg or f"{float(value)!r} is out of range" in msg
    assert msg.endswith(f"allowed: {allowed}")


@pytest.mark.parametrize(
    "override, expected",
    [
        ("tracking.coarse_iters=true", "expected int, got True (bool)"),
        ("tracking.coarse_iters=2.5", "expected int, got 2.5 (float)"),
        ("dynamics.theta=high", "expected float, got 'high' (str)"),
        ("loss.lambda_lo=false", "expected float, got False (bool)"),
        ("slam.dynamic=1", "expected bool, got 1 (int)"),
        ("render.backend=gpu", "expected one of 'auto', 'cpu', 'reference', 'gsplat', got 'gpu'"),
        ("render.background=[0, 0]", "expected 3 elements, got 2"),
        ("render.background=[0, 0, 2]", "'render.background[2]' in override 'render.background=[0, 0, 2]': 2.0 is out of range"),
        ("data.depth_scale=.nan", "must be finite"),
        ("data.depth_scale=", "expected float, got None"),
    ],
)
def test_bad_values_rejected(override: str, expected: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, [override])
    assert expected in str(info.value)
    assert f"override '{override}'" in str(info.value)


def test_int_accepted_for_float_and_canonicalised() -> None:
    cfg = load_config(None, ["mapping.scale_reg=3", "render.background=[1, 0, 0]"])
    assert cfg.mapping.scale_reg == 3.0 and isinstance(cfg.mapping.scale_reg, float)
    assert cfg.render.background == (1.0, 0.0, 0.0)


def test_lambda_order_checked(tmp_path: Path) -> None:
    path = _write(tmp_path / "l.yaml", "loss:\n  lambda_lo: 0.96\n")
    with pytest.raises(ConfigError) as info:
        load_config(path)
    msg = str(info.value)
    assert "'loss.lambda_lo' = 0.96" in msg and "'loss.lambda_up' = 0.95" in msg and "l.yaml" in msg
    load_config(path, ["loss.lambda_up=0.96"])  # equal bounds are allowed


def test_validation_runs_on_direct_construction() -> None:
    with pytest.raises(ConfigError, match="'loss.lambda_up': 2.0 is out of range"):
        LossConfig(lambda_up=2.0)
    with pytest.raises(ConfigError, match="lambda_lo"):
        GassidyConfig(loss=LossConfig(lambda_lo=0.95, lambda_up=0.9))
    with pytest.raises(ConfigError, match="theta"):
        dataclasses.replace(GassidyConfig().dynamics, theta=1.0)


def test_empty_section_and_file_allowed(tmp_path: Path) -> None:
    assert load_config(_write(tmp_path / "e.yaml", "")) == GassidyConfig()
    assert load_config(_write(tmp_path / "s.yaml", "tracking:\n")) == GassidyConfig()


# ---------------------------------------------------------------- overrides


def test_overrides_parsed_as_yaml() -> None:
    cfg = load_config(
        "tum",
        [
            "tracking.coarse_iters=12",
            "tracking.lr_rotation=1e-5",  # YAML 1.1 would read this as a string
            " dynamics.theta = 0.9 ",
            "dynamics.aic_rule=paper_literal",
            "slam.dynamic=false",
        ],
    )
    assert cfg.tracking.coarse_iters == 12
    assert cfg.tracking.lr_rotation == 1e-5
    assert cfg.dynamics.theta == 0.9
    assert cfg.dynamics.aic_rule == "paper_literal"
    assert cfg.slam.dynamic is False


def test_later_override_wins() -> None:
    assert load_config(None, ["tracking.coarse_iters=5", "tracking.coarse_iters=7"]).tracking.coarse_iters == 7


@pytest.mark.parametrize("bad", ["tracking.coarse_iters", "coarse_iters=3", "=3", "tracking.=3", ".x=1"])
def test_override_format_errors(bad: str) -> None:
    with pytest.raises(ConfigError, match="must look like section.key=value") as info:
        load_config(None, [bad])
    assert repr(bad) in str(info.value)


def test_override_unknown_key_names_the_override() -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, ["tracking.coarse_iter=3"])
    msg = str(info.value)
    assert "override 'tracking.coarse_iter=3'" in msg and "did you mean 'coarse_iters'" in msg


def test_apply_overrides_returns_new_validated_config() -> None:
    cfg = load_config("bonn")
    new = apply_overrides(cfg, ["dynamics.theta=0.95", "loss.lambda_up=0.97"])
    assert new.dynamics.theta == 0.95 and new.loss.lambda_up == 0.97
    assert cfg.dynamics.theta == 0.999  # the input is untouched (frozen)
    assert new.mapping.downsample_first == 64  # non-overridden values kept
    with pytest.raises(ConfigError, match="override 'dynamics.theta=1'"):
        apply_overrides(cfg, ["dynamics.theta=1"])
    assert apply_overrides(cfg, "dynamics.seed=4").dynamics.seed == 4  # a lone string is one override


# ---------------------------------------------------------------- round-trip


def test_save_load_round_trip(tmp_path: Path) -> None:
    cfg = load_config("bonn", ["tracking.lr_translation=1e-7", "render.background=[0.25, 0.5, 1]", "data.max_depth_m=4.5"])
    out = save_config(cfg, tmp_path / "run" / "config.yaml")
    assert out.is_file()
    assert "inherit_from" not in out.read_text()
    assert load_config(out) == cfg
    assert config_from_dict(config_to_dict(cfg)) == cfg
