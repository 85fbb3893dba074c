"""LocalVideo's capture control: it takes as many frames as the segmenter asks for."""

from __future__ import annotations

import cv2
import numpy as np

from client.outgoing import LocalVideo
from client.video.capture import SyntheticScene, SyntheticSource
from client.video.segmentation import (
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
    assert np.array_equal(video.segmenter.background[..., 0], expected)
    # The threshold came from those same frames' noise, by the config's rule.
    sigma = background_model([scene.frame(i).bgr for i in range(views)], ColourMetric.LUMA)
    assert video.segmenter.config.threshold == SegmenterConfig().threshold_for(sigma.scene_sigma)


def test_one_view_capture_is_the_next_frame() -> None:
    scene = SyntheticScene(seed=3)
    video = LocalVideo(SyntheticSource(scene), segmenter=Segmenter(SegmenterConfig()))
    video.capture_background()
    video.next_payloads()
    luma = cv2.cvtColor(scene.frame(0).bgr, cv2.COLOR_BGR2GRAY).astype(np.float32)
    assert np.array_equal(video.segmenter.background[..., 0], luma)
    assert not video.mask.any()  # the frame it captured is its own background
    assert video.segmenter.config.threshold == SegmenterConfig().threshold
