"""Fly-through videos of a finished job: camera paths (`camera_path`), the H.264 MP4 writer (`encode`), the
render loop (`flythrough`) and the video job the runtime runs (`job`)."""

from worker.video.camera_path import PATH_KINDS, Keyframe, VideoConfig, camera_path
from worker.video.flythrough import render_video

__all__ = ["PATH_KINDS", "Keyframe", "VideoConfig", "camera_path", "render_video"]
