"""SFM_INCONSISTENT: a model whose cameras disagree with the two-view geometries pycolmap computed fails
instead of going to training. Real pycolmap on real images: temple's right model, temple's model with cameras
turned or moved (the same database, so the same pairs), and dino with a 4x lower SIFT threshold."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from worker.bench.sfm import compare_to_gt, load_middlebury_par
from worker.context import StageContext
from worker.datasets import datasets_dir
from worker.errors import PipelineError
from worker.ingest import IngestConfig, ingest
from worker.sfm import PRESETS, config_from, run_sfm
from worker.sfm.consistency import check, require_consistent

D = datasets_dir()


def rec_poses(rec) -> dict[str, np.ndarray]:
    """{name: c2w} of a pycolmap model (OpenCV axes), for compare_to_gt."""
    out = {}
    for iid in rec.reg_image_ids():
        im = rec.images[iid]
        m = np.eye(4)
        m[:3, :4] = np.asarray(im.cam_from_world().inverse().matrix())
        out[im.name] = m
    return out


@pytest.mark.slow
def test_dino_with_a_low_feature_threshold_is_measured_not_refused(tmp_path):
    """dino with a 4x lower SIFT threshold places 16/16 about 3 deg from the truth. A quarter of its pairs
    disagree with the model by more than 10 deg, under fox's right model's 43 %: the pairs cannot refuse it,
    and the report says how far they disagree."""
    dino = D / "middlebury_dinoSparseRing"
    ctx = StageContext(out_dir=tmp_path, threads=2)
    ing = ingest(dino, tmp_path / "ingest", IngestConfig(), ctx)
    cfg = config_from(peak_threshold=PRESETS["balanced"].peak_threshold / 4)
    run_sfm(ing, tmp_path / "sfm", cfg, ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    cons = rep["consistency"]
    assert rep["registered"] == 16 and cons["consistent"]
    assert 0.1 < cons["disagreeing_share"] <= cons["max_share"] and cons["worst_pairs"][0]["error_deg"] > 20
    import pycolmap

    rec = pycolmap.Reconstruction(str(tmp_path / "sfm" / "sparse" / "0"))
    res = compare_to_gt(rec_poses(rec), load_middlebury_par(dino / "dinoSR_par.txt"))
    assert res["registered"] == 16 and res["rot_err_median_deg"] > 1.5, res["rot_err_median_deg"]


def _temple_model(temple_run, tmp_path):
    import pycolmap

    tmp = temple_run[0]
    rec = pycolmap.Reconstruction(str(tmp / "sfm" / "sparse" / "0"))
    db = tmp_path / "database.db"
    shutil.copyfile(tmp / "sfm" / "database.db", db)
    return rec, db


def test_temple_is_consistent_and_turned_cameras_are_not(temple_run, tmp_path):
    import pycolmap

    rec, db = _temple_model(temple_run, tmp_path)
    cfg = PRESETS["balanced"]
    good = check(rec, db, cfg)
    assert good["consistent"] and good["pair_error_deg"]["max"] < cfg.consistency_pair_deg
    require_consistent(good)
    # turn every other camera by 30 deg: their pairs disagree, the model is refused
    ids = sorted(rec.reg_image_ids())[::2]
    turn = pycolmap.Rotation3d(np.array([0.0, np.sin(np.radians(15)), 0.0, np.cos(np.radians(15))]))
    for iid in ids:
        im = rec.images[iid]
        pose = im.cam_from_world()
        im.frame.rig_from_world = pycolmap.Rigid3d(turn * pose.rotation, turn * pose.translation)
    bad = check(rec, db, cfg)
    assert not bad["consistent"] and bad["disagreeing_share"] > cfg.consistency_max_share
    names = {rec.images[i].name for i in ids}
    assert all(set(p["pair"]) & names for p in bad["worst_pairs"])
    with pytest.raises(PipelineError) as e:
        require_consistent(bad)
    assert e.value.code == "SFM_INCONSISTENT"


def test_a_camera_moved_inside_the_points_is_reported(temple_run, tmp_path):
    import pycolmap

    rec, db = _temple_model(temple_run, tmp_path)
    assert check(rec, db, PRESETS["balanced"])["cameras_inside"] == []
    iid = sorted(rec.reg_image_ids())[0]
    im = rec.images[iid]
    centre = np.median(np.array([p.xyz for p in rec.points3D.values()]), axis=0)
    pose = im.cam_from_world()
    # same orientation, centre moved into the middle of the object
    im.frame.rig_from_world = pycolmap.Rigid3d(pose.rotation, -(np.asarray(pose.rotation.matrix()) @ centre))
    rep = check(rec, db, PRESETS["balanced"])
    assert rep["cameras_inside"] == [im.name] and rep["near_share_max"] > rep["near_share_limit"]
