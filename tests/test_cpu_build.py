"""Where the CPU rasterizer is built, and what a start says when a killed build left its lock
(torch's loader waits for that file to go, without a word). torch's ``load`` is replaced here,
so nothing is compiled."""
from __future__ import annotations

import logging
import shutil

import pytest

from gassidy_core.render import cpu as cpu_ext


@pytest.fixture
def fresh_loader(monkeypatch, tmp_path):
    """load_extension as on a fresh start, building into tmp_path, with torch's load recorded."""
    import torch.utils.cpp_extension as cpp

    calls = []
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path / "ext"))
    monkeypatch.setattr(cpu_ext, "_module", None)
    monkeypatch.setattr(cpu_ext, "_error", None)
    monkeypatch.setattr(cpu_ext.shutil, "which", lambda name: "/usr/bin/c++")
    monkeypatch.setattr(cpp, "load", lambda **kw: calls.append(kw) or object())
    return calls, tmp_path / "ext"


def test_the_build_goes_to_its_own_folder_under_the_extension_root(fresh_loader, caplog):
    calls, root = fresh_loader
    with caplog.at_level(logging.WARNING, logger="gassidy.render"):
        cpu_ext.load_extension()
    (kw,) = calls
    assert kw["build_directory"] == str(root / kw["name"])
    assert (root / kw["name"]).is_dir()
    assert not caplog.records                 # no lock, nothing to say


def test_a_lock_left_by_a_killed_build_is_named_before_the_wait(fresh_loader, caplog):
    calls, root = fresh_loader
    lock = cpu_ext.build_directory(cpu_ext.extension_name()) / "lock"
    lock.parent.mkdir(parents=True)
    lock.touch()
    with caplog.at_level(logging.WARNING, logger="gassidy.render"):
        cpu_ext.load_extension()
    assert len(calls) == 1
    (record,) = caplog.records
    assert str(lock) in record.getMessage() and "delete it" in record.getMessage()


def test_two_checkouts_with_the_same_sources_keep_separate_builds(monkeypatch, tmp_path):
    """Same file contents in another folder: another key, so neither rebuilds the other's."""
    copies = []
    for src in cpu_ext._SOURCES:
        dst = tmp_path / src.name
        shutil.copyfile(src, dst)
        copies.append(dst)
    here = cpu_ext.extension_name()
    monkeypatch.setattr(cpu_ext, "_SOURCES", tuple(copies))
    assert cpu_ext.extension_name() != here
    assert cpu_ext.extension_name() == cpu_ext.extension_name()   # stable for one folder
