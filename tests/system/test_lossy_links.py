"""Scenario 2: 10% and 30% random loss of every incoming packet (UDP and TCP, nftables) on two
clients' links, while a third person on a clean link talks, sends video and chats, and an
editor edits the world.

Asserted: every chat line reaches both lossy clients (SRM repair); every edit is applied (both
end on the server's version and digest; updates lost on the group are repaired from the
journal, and the scene stream retransmits); once the loss stops, each lossy client's picture of
the speaker is whole again within one refresh period of the CU-SeeMe encoder; audio loss was
concealed and reported.
"""

from __future__ import annotations

import math
import time

import pytest
from trial import EDITOR, WORLD, agent_result, ssrc_names, wait_for

from client.outgoing import VIDEO_FPS
from protocol.cuseeme import CuSeeMeEncoder
from tests.processes import stop

pytestmark = [pytest.mark.system, pytest.mark.slow]

ALSA_VOICE = "/usr/share/sounds/alsa/Front_Center.wav"
LOSSES = {"bert": 10, "cora": 30}
LINES = [f"line {n}: {'x' * (3 * n)}" for n in range(12)]
CHAT_AT_S = 10.0  # after anne starts: she is heard by then, and the loss is on
LOSS_S = 15.0  # from when she is heard: past her last chat line
EDITS = 12
REFRESH_S = CuSeeMeEncoder().refresh_frames / VIDEO_FPS  # the encoder clients send with
SLACK_S = 5 / VIDEO_FPS  # the frames in flight, the step that logs it, a busy machine
STAY_S = 240.0  # outlasts the trial on a loaded machine: the clients are stopped after it
MEET_S = 60.0  # anne's start on a loaded machine; that she chats only under loss is asserted
SETTLE_S = 60.0


def test_lossy_links(trial):
    _, anne_host, bert_host, cora_host = trial.lab.hosts
    listeners = {name: trial.start_client(host, name, [{"wait": STAY_S}], "--no-audio", room="A")
                 for name, host in (("bert", bert_host), ("cora", cora_host))}  # fmt: skip
    hosts = {"bert": bert_host, "cora": cora_host}
    up = wait_for(lambda: all(c.kinds("stats") for c in listeners.values()), 60)
    assert up, "the listeners did not start"
    chat = [{"wait": CHAT_AT_S}]
    for line in LINES:
        chat += [{"say": line}, {"wait": 0.3}]
    anne = trial.start_client(anne_host, "anne", [*chat, {"wait": STAY_S}], "--wav", ALSA_VOICE,
                              room="A")  # fmt: skip
    met = wait_for(lambda: all("anne" in ssrc_names(c).values() for c in listeners.values()),
                   MEET_S)  # fmt: skip
    assert met, f"the listeners did not hear anne within {MEET_S} s of her launch"
    for name, host in hosts.items():
        host.drop_incoming(LOSSES[name], everything=True)
    lossy_from = time.monotonic()
    editor = trial.start_agent(trial.server_host, "edit-burst", trial.url, WORLD, EDITOR,
                               str(EDITS), str(trial.folder / "acks.jsonl"))  # fmt: skip
    agent_result(editor)
    time.sleep(max(0.0, lossy_from + LOSS_S - time.monotonic()))
    for host in hosts.values():
        host.drop_incoming(0)
    lossless_from = time.monotonic()
    served = trial.agent(anne_host, "digest", trial.url, WORLD)

    def settled(client) -> bool:
        """Every line heard, and reported past the refresh period after the loss on the
        served version."""
        heard = {e["text"] for e in client.kinds("chat")}
        last = client.kinds("stats")[-1:]
        return set(LINES) <= heard and any(
            e["time"] > lossless_from + REFRESH_S + SLACK_S
            and e["stats"]["version"] == served["version"]
            for e in last
        )

    wait_for(lambda: all(map(settled, listeners.values())), SETTLE_S)
    for client in (*listeners.values(), anne):
        stop(client.process)  # SIGTERM ends a headless client cleanly (exit 0)
        client.finish()

    sent = anne.kinds("chat-sent")
    assert [e["text"] for e in sent] == LINES
    assert all(lossy_from < e["time"] < lossless_from for e in sent), "chat not under loss"
    anne_ssrc = next(s for s, n in ssrc_names(*listeners.values()).items() if n == "anne")
    print()
    for name, client in listeners.items():
        heard = [e["text"] for e in client.kinds("chat") if e.get("ssrc") == anne_ssrc]
        assert sorted(heard) == sorted(LINES), f"{name} missed chat lines"
        final = client.last_stats()
        assert (final["version"], final["digest"]) == (served["version"], served["digest"])
        assert served["version"] == EDITS
        broken, whole = picture_timeline(client.read_events(), anne_ssrc)
        # Never whole before the loss (joined mid-stream), or broken under it: the loss bit.
        hit = [t for t in broken if t > lossy_from] or whole[0] > lossy_from
        assert hit, f"{name}'s picture of anne came through the loss whole: no loss applied?"
        assert not [t for t in broken if t > lossless_from + SLACK_S], f"{name}: loss after stop"
        last_broken = max(broken, default=0.0)
        recovered = min((t for t in whole if t > last_broken), default=math.inf) - lossless_from
        assert recovered <= REFRESH_S + SLACK_S, f"{name}: whole {recovered:.2f} s after the loss"
        under = [e["stats"] for e in client.kinds("stats")
                 if lossy_from <= e["time"] <= lossless_from]  # fmt: skip
        concealed = max(s["concealed"] for s in under)
        assert concealed > 0, f"{name} concealed no audio under {LOSSES[name]}% loss"
        print(
            f"{name} ({LOSSES[name]}% loss of all incoming): {len(heard)}/{len(LINES)} chat "
            f"lines; {EDITS}/{EDITS} edits (version and digest as served, "
            f"{final['repairs']} repaired from the journal); anne's picture broken "
            f"{len(broken)} times, whole {recovered:+.2f} s after the loss stopped (refresh "
            f"period {REFRESH_S:.1f} s); {concealed} of anne's audio frames concealed"
        )


def picture_timeline(events: list[dict], ssrc: int) -> tuple[list[float], list[float]]:
    """When the client reported `ssrc`'s picture broken, and when whole."""
    times = {"video-broken": [], "video-whole": []}
    for event in events:
        if event["kind"] in times and event.get("ssrc") == ssrc:
            times[event["kind"]].append(event["time"])
    return times["video-broken"], times["video-whole"]
