"""A participant's picture is reported whole again once every square has arrived after a loss:
conditional replenishment refreshes each square once per refresh period, so it takes at most
that long (regression: nothing told when video had recovered, so the lossy-network trial
could not measure it)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from client.net.media import VIDEO, Datagram
from client.outgoing import Outgoing
from client.participants import ParticipantTable, VideoBroken, VideoWhole
from protocol import cuseeme


def _reports(refresh: int, frames: int, lost_frame: int) -> list[tuple[int, str]]:
    """(frame, "whole" or "broken") as a receiver reported the sender's picture, when every
    packet of `lost_frame` was lost."""
    ada, table = Outgoing("ada"), ParticipantTable(own_ssrc=1)
    encoder = cuseeme.CuSeeMeEncoder(refresh_frames=refresh)
    image = np.random.default_rng(refresh).integers(0, 16, (120, 160), dtype=np.uint8)
    reports = []
    for frame in range(frames):
        for packet in ada.video_packets(encoder.encode(image).payloads, frame / 10):
            if frame != lost_frame:
                table.handle(Datagram(packet, "239.255.9.1", VIDEO, ("10.0.0.2", 1)), frame / 10)
        for event in table.take_events():
            if isinstance(event, VideoWhole | VideoBroken):
                reports.append((frame, "whole" if isinstance(event, VideoWhole) else "broken"))
    return reports


@settings(max_examples=20, deadline=None)
@given(refresh=st.integers(2, 40), lost=st.integers(5, 60))
def test_whole_again_one_refresh_period_after_a_loss(refresh: int, lost: int) -> None:
    # A still image: the first frame sends every square, later ones only the squares due for
    # refresh, square s on frames f with (f + s) % refresh == 0. After the loss, the frames
    # lost+1 .. lost+refresh bring every square once: whole when the last of them arrives.
    # The loss is noticed at the next packet (frame lost+1).
    reports = _reports(refresh, lost + refresh + 10, lost)
    assert reports == [(0, "whole"), (lost + 1, "broken"), (lost + refresh, "whole")]
