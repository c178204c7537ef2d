"""Fly-throughs of finished jobs rendered by their own method and encoded as H.264 MP4: the file decodes to
the frames and size asked for, and they show the scene (not a constant colour)."""

import json

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from tests.video.jobs import make_gaussians_job, make_nerf_job
from worker.context import StageContext
from worker.errors import Canceled
from worker.video import VideoConfig, render_video
from worker.video.encode import Mp4Writer


def decode(path) -> tuple[list[np.ndarray], str]:
    with av.open(str(path)) as c:
        codec = c.streams.video[0].codec_context.name
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)], codec


def assert_not_blank(frames: list[np.ndarray]) -> None:
    for f in frames:
        assert f.std() > 8, f"a blank frame (std {f.std():.1f})"
    assert len({f.tobytes() for f in frames}) == len(frames) or len(frames) == 1  # the camera moves


@pytest.mark.parametrize("method", ["gaussians", "nerf"])
def test_video_decodes_to_the_frames_and_size_asked(tmp_path, method):
    job = (make_gaussians_job if method == "gaussians" else make_nerf_job)(tmp_path / "job")
    events = []
    ctx = StageContext(out_dir=tmp_path, on_event=lambda k, d: events.append((k, d)))
    stats = render_video(job, VideoConfig(path="orbit", seconds=0.5, fps=10, width=96, height=64), tmp_path / "v.mp4",
                         ctx)
    frames, codec = decode(tmp_path / "v.mp4")
    assert codec == "h264" and len(frames) == 5 == stats["frames"] and stats["method"] == method
    assert all(f.shape == (64, 96, 3) for f in frames)
    if method == "gaussians":  # the seeded nerf field is a haze; the gaussians are a coloured ball
        assert_not_blank(frames)
    else:
        assert all(f.std() > 1 for f in frames)
    progress = [d["progress"] for k, d in events if k == "progress"]
    assert progress[-1] == 1.0 and progress == sorted(progress)
    assert not list(tmp_path.glob("*.tmp"))


def test_cancel_stops_between_frames_and_leaves_no_video(tmp_path):
    job = make_gaussians_job(tmp_path / "job")
    canceled = {"flag": False, "frames": 0}

    def on_event(kind: str, data: dict) -> None:
        if kind == "progress":
            canceled["frames"] = data["metrics"]["frames_done"]
            if canceled["frames"] == 3:  # cancel arrives during the third frame; the next poll sees it
                canceled["flag"] = True
                ctx._last_cancel_poll = -1e9

    ctx = StageContext(out_dir=tmp_path, cancel_check=lambda: canceled["flag"], on_event=on_event)
    with pytest.raises(Canceled):
        render_video(job, VideoConfig(path="orbit", seconds=20, fps=10, width=64, height=64), tmp_path / "v.mp4", ctx)
    assert canceled["frames"] == 3
    assert not (tmp_path / "v.mp4").exists() and not list(tmp_path.glob("*.tmp"))


def test_odd_sizes_are_refused_before_anything_is_written(tmp_path):
    with pytest.raises(ValueError, match="even"):
        Mp4Writer(tmp_path / "v.mp4", 65, 64, 24)


def test_an_sfm_job_has_nothing_to_fly_through(tmp_path):
    from tests.video.jobs import write_scene

    write_scene(tmp_path / "job", "sfm")
    with pytest.raises(ValueError, match="no trained field"):
        render_video(tmp_path / "job", VideoConfig(), tmp_path / "v.mp4")


def test_photofield_render_writes_the_mp4_offline(tmp_path):
    from server.cli import app

    job = make_gaussians_job(tmp_path / "job")
    keys = tmp_path / "keys.json"
    keys.write_text(json.dumps([{"position": [3, 0, 1], "look_at": [0, 0, 0]},
                                {"position": [0, 3, 1], "look_at": [0, 0, 0]},
                                {"position": [-3, 0, 0.5], "look_at": [0, 0, 0]}]))
    out = tmp_path / "fly.mp4"
    r = CliRunner().invoke(app, ["render", str(job), "--path", "keyframes", "--keyframes", str(keys), "--seconds",
                                 "1", "--fps", "6", "--width", "80", "--height", "64", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert json.loads(r.output.strip().splitlines()[-1])["frames"] == 6
    frames, _ = decode(out)
    assert len(frames) == 6 and frames[0].shape == (64, 80, 3)
    assert_not_blank(frames)
    bad = CliRunner().invoke(app, ["render", str(job), "--path", "keyframes", "--out", str(tmp_path / "x.mp4")])
    assert bad.exit_code == 2 and "two keyframes" in bad.output
