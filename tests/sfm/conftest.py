"""The temple SfM run the SfM test modules share (one run per session)."""

from __future__ import annotations

import pytest

from worker.context import StageContext
from worker.datasets import datasets_dir
from worker.ingest import IngestConfig, ingest
from worker.sfm import PRESETS, run_sfm

TEMPLE = datasets_dir() / "middlebury_templeSparseRing"


@pytest.fixture(scope="session")
def temple_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("temple")
    events: list = []
    ctx = StageContext(out_dir=tmp, threads=2, on_event=lambda k, d: events.append((k, d)))
    ing = ingest(TEMPLE, tmp / "ingest", IngestConfig(), ctx)
    scene = run_sfm(ing, tmp / "sfm", PRESETS["balanced"], ctx)
    return tmp, ing, scene, events
