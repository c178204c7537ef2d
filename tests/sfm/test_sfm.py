"""SfM with real pycolmap on real images: temple against its ground truth, failure codes on real cases,
video (sequential matching), cancellation inside pycolmap calls, and the output contract."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from worker.bench.sfm import compare_to_gt, load_middlebury_par, scene_poses
from worker.context import StageContext
from worker.datasets import datasets_dir
from worker.errors import Canceled, PipelineError
from worker.ingest import IngestConfig, ingest
from worker.sfm import PRESETS, SfmConfig, assign_split, config_from, run_sfm

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
D = datasets_dir()
TEMPLE = D / "middlebury_templeSparseRing"
THREADS = 2


def ctx_for(tmp: Path, **kw) -> StageContext:
    return StageContext(out_dir=tmp, threads=THREADS, **kw)


def test_temple_16_of_16_accurate(temple_run):
    tmp, ing, scene, _ = temple_run
    assert len(scene.cameras) == 16
    gt = load_middlebury_par(TEMPLE / "templeSR_par.txt")
    poses, focals = scene_poses(scene)
    res = compare_to_gt(poses, gt, focals)
    assert res["registered"] == 16 and not res["missing"]
    assert res["rot_err_median_deg"] < 0.5 and res["rot_err_max_deg"] < 1.5
    assert res["centre_err_median_rel"] < 0.01
    assert res["focal_err_median_rel"] < 0.01  # focal recovered to 1% (GT 1520.4 px)


def test_temple_output_contract(temple_run):
    tmp, ing, scene, events = temple_run
    sfm = tmp / "sfm"
    for f in ("cameras.bin", "images.bin", "points3D.bin"):
        assert (sfm / "sparse" / "0" / f).is_file()
    rep = json.loads((sfm / "report.json").read_text())
    assert rep["registered"] == 16 and rep["total"] == 16 and rep["unregistered"] == []
    assert rep["matcher"] == "exhaustive" and rep["mapper"] == "global"
    assert 0 < rep["mean_reproj_error"] < 1.0 and rep["components"] == [16]
    assert rep["seed"] == 0 and rep["options"]["max_features"] == PRESETS["balanced"].max_features
    assert {"features", "matching", "mapping_global", "intrinsics", "undistort"} <= set(rep["timings"])
    # a camera walked round the object: its matches move between views
    still = rep["static_background"]
    assert still["pairs"] > 20 and still["static_pairs"] <= 0.1 * still["pairs"]
    # temple asks for its principal point (T = 45 > 13.8; 3 % of the width from the centre, the truth is
    # 2.8 % off): refined; fixed at the centre the median rotation error is 0.83 deg
    intr = rep["intrinsics"]
    assert intr["principal_point"] == "refined" and intr["test"]["statistic"] > intr["test"]["limit"] > 13
    assert all(c["plausible"] for c in intr["cameras"]) and intr["fixed"]["cameras"][0]["pp_offset"] == [0, 0]
    assert rep["repeatability"]["seed"] == 0 and rep["repeatability"]["deterministic"] is True
    cons = rep["consistency"]  # the model agrees with its image pairs (worker/sfm/consistency.py)
    assert cons["consistent"] and cons["pairs"] > 20 and cons["disagreeing_share"] <= cons["max_share"]
    assert cons["cameras_inside"] == [] and "consistency" in rep["timings"]
    # PINHOLE cameras over undistorted images written under sfm/images, all train
    import cv2

    for c in scene.cameras:
        p = Path(c.image_path)
        assert p.parent == sfm / "images" and p.is_file()
        im = cv2.imread(str(p))
        assert im.shape[:2] == (c.height, c.width)
        assert c.split == "train" and c.fx > 0 and 0 < c.cx < c.width
    assert len(scene.points) > 300 and scene.colors.shape == scene.points.shape
    assert scene.source == "sfm" and scene.bounded
    # normalised frame: cameras at ~3 from the focus, +z is the cameras' up
    centres = np.stack([c.c2w_np[:3, 3] for c in scene.cameras])
    assert abs(np.linalg.norm(centres, axis=1).mean() - 3.0) < 0.3
    up = np.mean([-c.c2w_np[:3, 1] for c in scene.cameras], axis=0)
    assert up[2] / np.linalg.norm(up) > 0.99
    # to_input maps back to the sparse model's frame
    import pycolmap

    rec = pycolmap.Reconstruction(str(sfm / "sparse" / "0"))
    for c in scene.cameras[:4]:
        C = rec.find_image_with_name(c.name).projection_center()
        back = (scene.to_input @ np.append(c.c2w_np[:3, 3], 1))[:3]
        assert np.allclose(back, C, atol=1e-6 * max(1.0, float(np.abs(C).max())))
    # progress per stage
    msgs = [d["message"] for k, d in events if k == "progress"]
    assert any(m.startswith("extracting features") for m in msgs)
    assert any(m.startswith("matching") for m in msgs) and any(m.startswith("mapping") for m in msgs)
    assert msgs[-1] == "registered 16/16"


def _as_reference(scene) -> dict[str, dict[str, np.ndarray]]:
    """A scene's cameras as compare_to_gt's ground truth ({name: K, R, t}, world -> camera)."""
    ref = {}
    for c in scene.cameras:
        R = c.c2w_np[:3, :3].T
        ref[c.name] = {"K": np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1]]), "R": R,
                       "t": -R @ c.c2w_np[:3, 3]}
    return ref


def test_temple_repeatable_three_runs(temple_run, tmp_path):
    """Same images, options and seed (0): the same registered set and the same poses (within 1e-3 deg after
    a Sim(3) alignment) three runs in a row. Before image ids were fixed to name order, the threaded
    extractor numbered images as they finished, and runs drifted by up to 0.04 deg (and, now and then, into
    another principal point / rotation trade-off, 1.4 deg from the truth)."""
    import pycolmap

    _, _, first, _ = temple_run
    ref = _as_reference(first)
    reports = []
    for k in range(2):
        tmp = tmp_path / f"run{k}"
        ctx = ctx_for(tmp)
        ing = ingest(TEMPLE, tmp / "ingest", IngestConfig(), ctx)
        scene = run_sfm(ing, tmp / "sfm", PRESETS["balanced"], ctx)
        assert {c.name for c in scene.cameras} == set(ref)
        poses, focals = scene_poses(scene)
        res = compare_to_gt(poses, ref, focals)
        assert not res["missing"] and res["registered"] == len(ref)
        assert res["rot_err_max_deg"] < 1e-3, res["rot_err_max_deg"]
        assert res["centre_err_max_rel"] < 1e-5 and res["focal_err_median_rel"] < 1e-6
        reports.append(json.loads((tmp / "sfm" / "report.json").read_text()))
        db = pycolmap.Database.open(str(tmp / "sfm" / "database.db"))
        try:  # image ids follow the names
            ims = sorted(db.read_all_images(), key=lambda im: im.image_id)
            assert [im.name for im in ims] == sorted(im.name for im in ims)
        finally:
            db.close()
    a, b = reports
    assert a["intrinsics"]["principal_point"] == b["intrinsics"]["principal_point"]
    # threaded Ceres sums: focal and principal point agree to ~1e-5 px, k to ~1e-7 (not bitwise)
    assert np.allclose(a["cameras"][0]["params"], b["cameras"][0]["params"], rtol=1e-6, atol=1e-6)


def test_intrinsics_plausibility():
    import pycolmap

    from worker.sfm.intrinsics import assess_camera

    cam = pycolmap.Camera.create_from_model_name(1, "SIMPLE_RADIAL", 1000.0, 640, 480)
    assert assess_camera(cam, None, 0.1, 0.2)["plausible"]
    assert assess_camera(cam, 1100.0, 0.1, 0.2)["plausible"]
    bad_focal = assess_camera(cam, 1500.0, 0.1, 0.2)
    assert not bad_focal["plausible"] and "EXIF prior" in bad_focal["why"][0]
    cam.params = [1000.0, 320.0 + 0.15 * 640, 240.0, 0.0]
    off = assess_camera(cam, None, 0.1, 0.2)
    assert not off["plausible"] and off["pp_offset"] == [0.15, 0.0] and "principal point" in off["why"][0]


def test_narrow_crop_keeps_the_principal_point_at_the_centre(tmp_path, datasets):
    """A 560x420 crop of 16 dtu_scan65 views (a narrow field; the true principal point 12 px right of the
    crop's centre): refined, it wandered 37 px right at a 0.3 % lower reprojection error (T = 3, under the
    test's 13.8), and the median rotation error went from 0.67 to 1.5 deg. Now it stays fixed at the centre
    and the report says why."""
    import cv2

    from worker.bench.sfm import load_dtu_cameras

    dtu = datasets / "dtu_scan65"
    up = tmp_path / "up"
    up.mkdir()
    for p in sorted((dtu / "image").glob("*.png"))[::2][:16]:
        cv2.imwrite(str(up / p.name), cv2.imread(str(p))[90:90 + 420, 120:120 + 560])
    ctx = ctx_for(tmp_path)
    ing = ingest(up, tmp_path / "ingest", IngestConfig(), ctx)
    scene = run_sfm(ing, tmp_path / "sfm", PRESETS["balanced"], ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    intr = rep["intrinsics"]
    assert intr["principal_point"] == "fixed" and "too little" in intr["reason"], intr["reason"]
    assert intr["test"]["statistic"] < intr["test"]["limit"] / 2
    assert intr["refined"]["cameras"][0]["pp_offset"][0] > 0.03  # where it would have gone
    f, cx, cy = rep["cameras"][0]["params"][:3]
    assert (cx, cy) == (280.0, 210.0)
    res = compare_to_gt(scene_poses(scene)[0], load_dtu_cameras(dtu / "cameras.npz"))
    assert res["registered"] == 16 and res["rot_err_median_deg"] < 1.0, res["rot_err_median_deg"]


def _cams_at(centres):
    from worker.scene import Camera, Scene

    cams = []
    for i, c in enumerate(centres):
        m = np.eye(4)
        m[:3, 3] = c
        cams.append(Camera(f"{i:04d}.jpg", "", 64, 48, 50.0, 50.0, 32.0, 24.0, m.tolist(), "train"))
    return Scene(cameras=cams)


def test_every_8th_never_holds_out_the_ends_of_a_walk():
    n = 25  # a walk: 0 and 24 are both multiples of 8 and ends of the path
    walk = _cams_at([(0.1 * i, 0.0, 0.0) for i in range(n)])
    assign_split(walk, "every-8th")
    assert [c.name for c in walk.test] == ["0008.jpg", "0016.jpg"]
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)  # a ring closes: its first view is not an end
    ring = _cams_at([(np.cos(a), np.sin(a), 0.0) for a in t])
    assign_split(ring, "every-8th")
    assert [c.name for c in ring.test] == ["0000.jpg", "0008.jpg", "0016.jpg", "0024.jpg"]
    rng = np.random.default_rng(0)  # unordered photos trace no path
    scattered = _cams_at(rng.normal(size=(n, 3)))
    assign_split(scattered, "every-8th")
    assert len(scattered.test) == 4


def test_assign_split(temple_run):
    _, _, scene, _ = temple_run
    assign_split(scene, "every-8th")
    test = [c.name for c in scene.test]
    assert test == ["templeSR0001.png", "templeSR0009.png"]
    assign_split(scene, "test")  # known split kept
    assert [c.name for c in scene.test] == test
    assign_split(scene, "none")
    assert not scene.test
    assign_split(scene, "test")  # no known split: every 8th
    assert len(scene.test) == 2
    with pytest.raises(ValueError):
        assign_split(scene, "bogus")
    for c in scene.cameras:
        c.split = "train"


def _stage_images(dst: Path, files: list[Path], prefix: str = "") -> Path:
    dst.mkdir(parents=True, exist_ok=True)
    for k, p in enumerate(files):
        (dst / f"{prefix or k}_{p.name}").write_bytes(p.read_bytes())
    return dst


def test_unrelated_images_no_reconstruction(tmp_path):
    # one photo from each of nine unrelated captures
    files = [sorted(TEMPLE.glob("*.png"))[0], sorted((D / "middlebury_dinoSparseRing").glob("*.png"))[0],
             sorted((D / "opensfm_lund" / "images").iterdir())[0], sorted((D / "ngp_fox" / "images").iterdir())[0],
             sorted((D / "beer_can_colmap" / "images").iterdir())[0],
             sorted((D / "hard_cake_8views" / "images").iterdir())[0],
             sorted((D / "hard_british_museum_internet" / "images").iterdir())[0],
             sorted((D / "dtu_scan65" / "image").iterdir())[0],
             sorted((D / "sceaux_castle" / "images").iterdir())[0]]
    up = _stage_images(tmp_path / "up", files)
    ctx = ctx_for(tmp_path)
    ing = ingest(up, tmp_path / "ingest", IngestConfig(max_size=800), ctx)
    assert len(ing.images) == 9
    with pytest.raises(PipelineError) as e:
        run_sfm(ing, tmp_path / "sfm", PRESETS["preview"], ctx)
    assert e.value.code in ("SFM_NO_RECONSTRUCTION", "SFM_LOW_REGISTRATION")
    assert e.value.hint
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["error"]["code"] == e.value.code and rep["total"] == 9


@pytest.mark.slow
def test_unrelated_set_mixed_in_low_registration(tmp_path):
    """The temple plus six photos of a cathedral: the temple is placed, the others are named."""
    lund = sorted((D / "opensfm_lund" / "images").iterdir())[::5][:6]
    up = _stage_images(tmp_path / "up", sorted(TEMPLE.glob("*.png")), "temple")
    _stage_images(up, lund, "lund")
    ctx = ctx_for(tmp_path)
    ing = ingest(up, tmp_path / "ingest", IngestConfig(max_size=640), ctx)
    scene = run_sfm(ing, tmp_path / "sfm", config_from("balanced", max_features=2048), ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["registered"] >= 16 and rep["total"] == 22
    assert {c.name for c in scene.cameras} >= {f"temple_{p.name}" for p in TEMPLE.glob("*.png")}
    w = {x.code: x for x in ctx.warnings}
    assert "SFM_LOW_REGISTRATION" in w  # 16/22 < 80%
    assert set(w["SFM_LOW_REGISTRATION"].details["unregistered"]) <= {f"lund_{p.name}" for p in lund}
    assert len(w["SFM_LOW_REGISTRATION"].details["unregistered"]) == 22 - rep["registered"]
    # below the fallback ratio the other mapper was tried too, and both results are reported
    assert [a["mapper"] for a in rep["mapping"]] == ["global", "incremental"]


@pytest.mark.slow
def test_video_uses_sequential_matching(tmp_path):
    from tests.ingest.test_ingest import write_fox_video

    v = tmp_path / "fox.mp4"
    write_fox_video(v, n=30)
    ctx = ctx_for(tmp_path)
    ing = ingest(v, tmp_path / "ingest", IngestConfig(video_frames=20), ctx)
    assert ing.kind == "video" and len(ing.images) == 20
    scene = run_sfm(ing, tmp_path / "sfm", config_from("preview", max_features=2048), ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["matcher"] == "sequential"
    assert rep["registered"] >= 16 and len(scene.cameras) == rep["registered"]


@pytest.mark.slow
def test_video_loop_closure_pairs_the_ends_of_a_ring(tmp_path):
    """The temple ring filmed in order: frame 16 looks at the same side as frame 1. Sequential matching
    with a short overlap never pairs them; the retrieval loop-closure pass must, and every frame registers."""
    import re

    import av
    import cv2

    v = tmp_path / "ring.mp4"
    with av.open(str(v), "w") as out:
        st = out.add_stream("libx264", rate=4)
        st.width, st.height = 640, 480
        st.pix_fmt = "yuv420p"
        for p in sorted(TEMPLE.glob("*.png")):
            img = np.ascontiguousarray(cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2RGB))
            for _ in range(2):
                for pkt in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    out.mux(pkt)
        for pkt in st.encode():
            out.mux(pkt)
    ctx = ctx_for(tmp_path)
    ing = ingest(v, tmp_path / "ingest", IngestConfig(video_frames=16), ctx)
    assert ing.kind == "video" and len(ing.images) == 16
    run_sfm(ing, tmp_path / "sfm", config_from("preview", max_features=2048, sequential_overlap=3), ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["matcher"] == "sequential" and rep["matching"]["loop_pairs"] > 0
    pairs = [line.split() for line in (tmp_path / "sfm" / "pairs_loop.txt").read_text().splitlines() if line]
    gaps = [abs(int(re.findall(r"\d+", a)[-1]) - int(re.findall(r"\d+", b)[-1])) for a, b in pairs]
    assert max(gaps) >= 12, gaps  # a pair across the ring's seam
    assert rep["registered"] == 16


def test_cancel_during_features(tmp_path):
    ing = ingest(TEMPLE, tmp_path / "ingest", IngestConfig(), ctx_for(tmp_path))
    ctx = ctx_for(tmp_path, cancel_check=lambda: True)
    with pytest.raises(Canceled):
        run_sfm(ing, tmp_path / "sfm", PRESETS["balanced"], ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["error"]["code"] == "CANCELED" and "mapping" not in rep


def test_cancel_during_global_mapping_stops_the_child(tmp_path):
    up = _stage_images(tmp_path / "up", sorted(TEMPLE.glob("*.png"))[:8], "t")
    ing = ingest(up, tmp_path / "ingest", IngestConfig(max_size=400), ctx_for(tmp_path))
    state = {"cancel": False}

    def on_event(kind, data):
        if kind == "progress" and data["message"].startswith("mapping"):
            state["cancel"] = True

    ctx = ctx_for(tmp_path, cancel_check=lambda: state["cancel"], on_event=on_event)
    with pytest.raises(Canceled):
        run_sfm(ing, tmp_path / "sfm", config_from("preview", max_features=512), ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["error"]["code"] == "CANCELED" and "features" in rep["timings"]
    assert not (tmp_path / "sfm" / "sparse" / "0" / "images.bin").exists()


def test_presets_and_config():
    assert {"preview", "balanced", "quality", "auto"} <= set(PRESETS)
    assert isinstance(PRESETS["balanced"], SfmConfig)
    c = config_from("quality", seed=7)
    assert c.seed == 7 and c.max_features == PRESETS["quality"].max_features
    json.dumps(c.to_dict())


@pytest.mark.slow
def test_retrieval_shortlist_for_large_sets(tmp_path):
    """The shortlist used above `exhaustive_max_images`, forced here on the temple: far fewer pairs."""
    ctx = ctx_for(tmp_path)
    ing = ingest(TEMPLE, tmp_path / "ingest", IngestConfig(), ctx)
    cfg = config_from("balanced", matcher="retrieval", retrieval_neighbors=5, max_features=2048)
    scene = run_sfm(ing, tmp_path / "sfm", cfg, ctx)
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["matcher"] == "retrieval"
    assert rep["matching"]["pairs"] < 16 * 15 // 2 * 0.6
    assert len(scene.cameras) >= 14


def test_known_poses_skip_sfm_but_write_the_model(tmp_path):
    import pycolmap

    ctx = ctx_for(tmp_path)
    ing = ingest(D / "nerf_synthetic_lego", tmp_path / "ingest", IngestConfig(), ctx)
    scene = run_sfm(ing, tmp_path / "sfm", PRESETS["balanced"], ctx)
    assert scene is ing.known_poses and len(scene.test) == 200  # splits kept
    rep = json.loads((tmp_path / "sfm" / "report.json").read_text())
    assert rep["skipped"] and rep["registered"] == 300
    rec = pycolmap.Reconstruction(str(tmp_path / "sfm" / "sparse" / "0"))
    assert rec.num_reg_images() == 300
    c = scene.cameras[0]
    C = rec.find_image_with_name(c.name).projection_center()
    assert np.allclose(C, (scene.to_input @ np.append(c.c2w_np[:3, 3], 1))[:3], atol=1e-4)


def _ring_cameras(n: int, radius: float = 3.0):
    """n cameras on a horizontal ring, each looking at the origin (OpenCV axes)."""
    from worker.scene import Camera

    cams = []
    for i in range(n):
        a = 2 * np.pi * i / n
        centre = np.array([radius * np.cos(a), radius * np.sin(a), 0.0])
        z = -centre / np.linalg.norm(centre)
        x = np.cross([0.0, 0.0, 1.0], z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([x, y, z], axis=1)
        c2w[:3, 3] = centre
        cams.append(Camera(f"{i:03d}.png", "", 64, 64, 50, 50, 32, 32, c2w.tolist()))
    return cams


def test_pose_neighbours_pair_adjacent_views_and_never_opposite_ones():
    from worker.sfm.triangulate import neighbor_pairs

    n, k = 24, 4
    pairs = neighbor_pairs(_ring_cameras(n), k)
    gaps = {min((j - i) % n, (i - j) % n) for i, j in pairs}
    assert gaps == {1, 2}  # each view with its two neighbours on either side
    assert all((min(i, (i + 1) % n), max(i, (i + 1) % n)) in pairs for i in range(n))
    assert len(pairs) == n * k // 2


def test_points_triangulated_from_known_poses_lie_on_the_object(tmp_path):
    """Lego's known poses, 20 training views, no SfM: the points land on the model (inside its bounding box,
    in front of the cameras), reproject within a pixel, never use a test view, and are cached by key."""
    from worker.scene import load_transforms
    from worker.sfm.triangulate import TriangulateConfig, triangulate_known

    full = load_transforms(D / "nerf_synthetic_lego")
    train = sorted(full.train, key=lambda c: c.name)[::5][:20]
    full.cameras = train + full.test[:5]
    cache = tmp_path / "cache"
    pts, cols, rep = triangulate_known(full, tmp_path / "a", TriangulateConfig(), ctx_for(tmp_path), cache=cache)
    assert rep["used"] and rep["views"] == 20 and len(pts) >= TriangulateConfig().min_points
    pairs = (tmp_path / "a" / "pairs.txt").read_text().split()
    assert set(pairs) <= {str(Path(c.image_path).resolve().relative_to(Path(train[0].image_path).resolve()
                                                                          .parent)) for c in train}
    assert rep["mean_reproj_error"] < 1.0
    # lego's model fits in about [-0.7, 0.7] x [-1.2, 1.2] x [-0.4, 1.1] in its input (Blender) frame
    inp = pts @ full.to_input[:3, :3].T + full.to_input[:3, 3]
    inside = (np.abs(inp[:, 0]) < 0.8) & (np.abs(inp[:, 1]) < 1.3) & (inp[:, 2] > -0.5) & (inp[:, 2] < 1.2)
    assert inside.mean() > 0.97, inside.mean()
    assert cols.shape == pts.shape and cols.dtype == np.uint8
    # the same views again: read from the scene's cache, not recomputed
    pts2, _, rep2 = triangulate_known(full, tmp_path / "b", TriangulateConfig(), ctx_for(tmp_path), cache=cache)
    assert rep2["reused"].startswith(str(cache)) and np.array_equal(pts, pts2)
    # one view fewer: a new key
    full.cameras = train[1:]
    _, _, rep3 = triangulate_known(full, tmp_path / "c", TriangulateConfig(min_points=10), ctx_for(tmp_path),
                                   cache=cache)
    assert "reused" not in rep3 and rep3["key"] != rep["key"]
