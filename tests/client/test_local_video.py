"""LocalVideo's capture control: it takes as many frames as the segmenter asks for."""

from __future__ import annotations

import cv2
import numpy as np

from client.outgoing import LocalVideo
from client.video.capture import OpenCVSource, SyntheticScene, SyntheticSource
from client.video.segmentation import (
    PRESETS,
    ColourMetric,
    Segmenter,
    SegmenterConfig,
    background_model,
)


def test_capture_takes_the_configured_number_of_frames_and_their_median() -> None:
    scene = SyntheticScene(seed=3, noise_sigma=4.0)
    views = 5
    video = LocalVideo(
        SyntheticSource(scene), segmenter=Segmenter(SegmenterConfig(capture_views=views))
    )
    video.capture_background()
    for _ in range(views - 1):
        video.next_payloads()
        assert not video.segmented and video.mask is None
    payloads = video.next_payloads()
    assert video.segmented and video.mask is not None and payloads
    luma = [cv2.cvtColor(scene.frame(i).bgr, cv2.COLOR_BGR2GRAY) for i in range(views)]
    expected = np.median(np.stack(luma), axis=0).astype(np.float32)
    assert np.array_equal(video.segmenter.background[0], expected)
    # The threshold came from those same frames' noise, by the config's rule.
    sigma = background_model([scene.frame(i).bgr for i in range(views)], ColourMetric.LUMA)
    assert video.segmenter.config.threshold == SegmenterConfig().threshold_for(sigma.scene_sigma)


def test_one_view_capture_is_the_next_frame() -> None:
    scene = SyntheticScene(seed=3)
    video = LocalVideo(SyntheticSource(scene), segmenter=Segmenter(SegmenterConfig()))
    video.capture_background()
    video.next_payloads()
    luma = cv2.cvtColor(scene.frame(0).bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    assert np.array_equal(video.segmenter.background[0], luma)
    assert not video.mask.any()  # the frame it captured is its own background
    assert video.segmenter.config.threshold == SegmenterConfig().threshold


def _room_with_a_visitor(path, empty_frames: int, frames: int) -> tuple[int, int, int, int]:
    """A 160x120 video file: a noisy, shaded wall, empty for `empty_frames`, then a dark
    figure standing in it; returns the figure's box (x0, y0, x1, y1)."""
    rng = np.random.default_rng(5)
    shade = np.tile(np.linspace(60, 200, 160), (120, 1))
    wall = np.dstack([shade + 10, shade, shade - 10])
    box = (60, 30, 100, 110)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10, (160, 120))
    for index in range(frames):
        frame = wall + rng.normal(0, 3, wall.shape)
        if index >= empty_frames:
            x0, y0, x1, y1 = box
            frame[y0:y1, x0:x1] = (40, 90, 160)  # a red-brown sweater, in BGR
        writer.write(np.clip(frame, 0, 255).astype(np.uint8))
    writer.release()
    return box


def test_the_tuned_preset_cuts_a_figure_out_of_a_real_video_file(tmp_path) -> None:
    config = PRESETS["tuned"]
    path = tmp_path / "visitor.avi"
    x0, y0, x1, y1 = _room_with_a_visitor(path, config.capture_views, config.capture_views + 10)
    video = LocalVideo(OpenCVSource(path), segmenter=Segmenter(config))
    video.capture_background()
    for _ in range(config.capture_views + 10):
        video.next_payloads()
    truth = np.zeros((120, 160), bool)
    truth[y0:y1, x0:x1] = True
    mask = video.mask.astype(bool)
    assert (mask & truth).sum() / truth.sum() > 0.95  # the figure is cut out
    assert (mask & ~truth).sum() / (~truth).sum() < 0.02  # and little of the wall with it
