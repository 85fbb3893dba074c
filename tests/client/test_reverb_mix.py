"""The session's optional room reverb: tuned from the listener's room (its box and absorption),
it leaves a tail after a voice stops, which the dry mix does not have."""

from __future__ import annotations

import numpy as np
import pytest

from client.audio.reverb import RoomAcoustics
from client.net.media import AUDIO, Datagram
from client.outgoing import Outgoing
from client.session import BLOCK_S, Session, SessionConfig
from tools.client_cli import _config, build_parser
from worlds.builder import RoomSpec, build_world
from worlds.compiled import compile_world

GROUP, ADA = "239.255.9.1", ("10.0.0.2", 5000)
HALL = RoomSpec("hall", [(0, 0), (10, 0), (10, 8), (0, 8)], floor=0.5, ceiling=4.5, absorption=0.2)
TONE = (0.3 * np.sin(2 * np.pi * 500 * np.arange(160) / 8000)).astype(np.float32)


def test_room_acoustics_are_the_rooms_box_and_absorption():
    compiled = compile_world(build_world([HALL], []))
    assert RoomAcoustics.of(compiled, 0) == RoomAcoustics(10.0, 8.0, 4.0, pytest.approx(0.2))


def _tail_energy(reverb: bool) -> tuple[float, float]:
    """Energy of the mix while Ada talks (0.2 s) and from 0.3 s after she stops."""
    compiled = compile_world(build_world([HALL], []))
    session = Session(SessionConfig("http://127.0.0.1:9", "hall", "me", reverb=reverb))
    session.compiled = compiled
    session.mixer.set_world(compiled)
    session.x, session.y, session.room = 3.0, 4.0, 0
    ada = Outgoing("ada")
    blocks = []
    for i in range(60):
        now = i * BLOCK_S
        if i < 10:
            session.table.handle(Datagram(ada.audio_packet(TONE), GROUP, AUDIO, ADA), now)
        blocks.append(session.mix_block(now))
    energy = [float(np.sum(b.astype(np.float64) ** 2)) for b in blocks]
    return sum(energy[:25]), sum(energy[40:])


def test_reverb_leaves_a_tail_the_dry_mix_does_not_have():
    dry_talk, dry_tail = _tail_energy(reverb=False)
    wet_talk, wet_tail = _tail_energy(reverb=True)
    assert dry_talk > 0 and dry_tail == 0.0
    assert wet_talk > dry_talk * 0.5 and 0 < wet_tail < wet_talk


@pytest.mark.parametrize(("flags", "wanted"), [((), False), (("--reverb",), True)])
def test_cuvr_client_reverb_flag_reaches_the_session(flags, wanted):
    args = build_parser().parse_args(
        ["--server", "http://127.0.0.1:8700", "--world", "hall", "--name", "me", *flags]
    )
    assert _config(args).reverb is wanted
