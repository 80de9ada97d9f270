"""Keep the suite away from the user's own segmentation models and mask caches.

The default segmenter (``--seg-model auto``) looks in ``$GASSIDY_MODELS``, in
``<cache>/models`` and in ultralytics' weights, and may fetch a model: on a machine
where one is found, every run of a sequence without masks would segment it first and
give other numbers. The session points ``$GASSIDY_CACHE`` at an empty folder, unsets
``$GASSIDY_MODELS`` and sets ``$GASSIDY_OFFLINE`` (subprocesses inherit them); tests
that want a model set these themselves.
"""
from __future__ import annotations

import pytest


@pytest.fixture(autouse=True, scope="session")
def _no_user_segmentation_models(tmp_path_factory):
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("GASSIDY_CACHE", str(tmp_path_factory.mktemp("gassidy_cache")))
        mp.delenv("GASSIDY_MODELS", raising=False)
        mp.setenv("GASSIDY_OFFLINE", "1")
        yield
