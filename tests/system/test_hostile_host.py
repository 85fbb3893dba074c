"""Scenario 4: a hostile host, a member of nothing, attacks a room for several seconds at
10,000 datagrams a second: scene updates signed with a key of its own to the update group,
random and oversized datagrams to every port of every room, and pose packets claiming the
SSRCs of the two people in the room.

The clients stay up, keep decoding each other, apply no forged update (a genuine edit posted
during the attack is applied, and they end on the server's version and digest), take no claimed
pose, hold no phantom participants, and report what they dropped.
"""

from __future__ import annotations

import time

import pytest
from trial import EDITOR, WORLD, agent_result, ssrc_names, wait_for

from client.outgoing import VIDEO_FPS
from tests.processes import stop

pytestmark = [pytest.mark.system, pytest.mark.slow]

ATTACK_S = 6.0
RATE = 10_000
STAY_S = 240.0  # outlasts the trial on a loaded machine: the clients are stopped after it
SETTLE_S = 30.0
DROPPED = ("malformed", "spoofed", "unvalidated", "updates_rejected")


def test_hostile_host_is_survived(trial):

    _, anne_host, bert_host, hostile_host = trial.lab.hosts
    anne = trial.start_client(anne_host, "anne", [{"wait": STAY_S}], "--no-audio", room="A")
    bert = trial.start_client(bert_host, "bert", [{"goto": [6, 3]}, {"wait": STAY_S}],
                              "--no-audio", room="A")  # fmt: skip
    assert wait_for(lambda: len(ssrc_names(anne, bert)) == 2, 40), "they never met"
    ssrcs = [str(s) for s in ssrc_names(anne, bert)]
    before = {c.name: c.last_stats() for c in (anne, bert)}
    started = time.monotonic()
    attack = trial.start_agent(hostile_host, "hostile", trial.url, WORLD, hostile_host.address,
                               "--seconds", str(ATTACK_S), "--rate", str(RATE),
                               *(f"--ssrc={s}" for s in ssrcs))  # fmt: skip
    time.sleep(ATTACK_S / 2)
    trial.agent(anne_host, "edit-burst", trial.url, WORLD, EDITOR, "1",
                str(trial.folder / "acks.jsonl"))  # fmt: skip
    sent = agent_result(attack)
    ended = time.monotonic()
    served = trial.agent(anne_host, "digest", trial.url, WORLD)

    def settled(client) -> bool:
        """Reported a second past the attack, on the served version."""
        last = client.kinds("stats")[-1:]
        return any(e["time"] > ended + 1 and e["stats"]["version"] == served["version"]
                   for e in last)  # fmt: skip

    wait_for(lambda: settled(anne) and settled(bert), SETTLE_S)
    for client in (anne, bert):
        stop(client.process)  # SIGTERM ends a headless client cleanly (exit 0)
        client.finish()
    print()
    print(f"hostile host sent {sent['sent']} in {sent['seconds']} s")
    for client in (anne, bert):
        stats = client.kinds("stats")
        window = [e for e in stats if started <= e["time"] <= ended + 1]
        during = [e["stats"] for e in window]
        seconds = window[-1]["time"] - window[0]["time"]
        final = stats[-1]["stats"]
        assert (final["version"], final["digest"]) == (served["version"], served["digest"]), (
            f"{client.name} applied a forged update, or missed the genuine one"
        )
        assert served["version"] == 1
        assert [s["heard"] for s in during] == [1] * len(during), "phantoms, or lost the other"
        took = {k: during[-1][k] - before[client.name][k] for k in DROPPED}
        assert took["updates_rejected"] > 0 and took["spoofed"] > 0 and took["malformed"] > 0
        frames = during[-1]["frames"] - during[0]["frames"]
        assert frames >= VIDEO_FPS * seconds / 4, f"{client.name} stopped decoding"
        print(
            f"{client.name}: dropped {took}; {frames} frames of the other decoded over "
            f"{seconds:.1f} s under attack; world version {final['version']} as served"
        )
