"""Scenario 3: the scene server is killed (SIGKILL) in the middle of an edit burst and started
again on the same state.

An editor on one host posts edits back to back and records each acknowledgement. Three
clients with video stand in room A on their own hosts. Afterwards: every acknowledged edit is
in the restarted server's journal with the content that was sent, every client reports the
server's world version and the digest of the world the server serves, each noticed the loss
and reconnected by itself, and their video kept being decoded while the server was down.
"""

from __future__ import annotations

import json
import os
import signal
import time

import pytest
from trial import EDITOR, WORLD, agent_result, frames_between, wait_for

from tests.processes import stop

pytestmark = [pytest.mark.system, pytest.mark.slow]

EDITS = 60
KILL_AFTER_ACKS = 15
DOWN_S = 4.0
STAY_S = 240.0  # outlasts the trial on a loaded machine: the clients are stopped once converged
CONVERGE_S = 60.0


def _acks(path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def test_server_crash_during_an_edit_burst(trial):

    _, *client_hosts = trial.lab.hosts
    names = ("anne", "bert", "cora")
    clients = [trial.start_client(host, name, [{"wait": STAY_S}], "--no-audio", room="A")
               for host, name in zip(client_hosts, names, strict=True)]  # fmt: skip
    assert wait_for(lambda: all(len(c.kinds("first-frame")) >= 2 for c in clients), 60), (
        "the clients never saw each other's video"
    )
    acks = trial.folder / "acks.jsonl"
    editor = trial.start_agent(client_hosts[0], "edit-burst", trial.url, WORLD, EDITOR,
                               str(EDITS), str(acks))  # fmt: skip
    assert wait_for(lambda: len(_acks(acks)) >= KILL_AFTER_ACKS, 60), trial.server_log()
    os.killpg(trial.server_process.pid, signal.SIGKILL)
    killed = time.monotonic()
    acked_before_kill = len(_acks(acks))
    trial.server_process.wait()
    time.sleep(DOWN_S)
    relaunched = time.monotonic()
    trial.start_server()
    burst = agent_result(editor)
    edits_done = time.monotonic()
    journal = trial.agent(client_hosts[0], "journal", trial.url, WORLD)
    served = trial.agent(client_hosts[0], "digest", trial.url, WORLD)
    wait_for(lambda: all(c.last_stats().get("version") == served["version"] for c in clients),
             CONVERGE_S)  # fmt: skip
    for client in clients:
        stop(client.process)  # SIGTERM ends a headless client cleanly (exit 0)
        client.finish()

    # No acknowledged edit is lost: each is in the journal, as sent.
    by_seq = {e["seq"]: e["ceilings"] for e in journal["entries"]}
    acknowledged = _acks(acks)
    assert len(acknowledged) == EDITS == burst["acked"]
    assert sorted(by_seq) == list(range(1, journal["version"] + 1)), "the journal has gaps"
    for ack in acknowledged:
        assert by_seq.get(ack["seq"]) == [ack["ceiling"]], f"acknowledged edit {ack} lost"
    unacknowledged = journal["version"] - len(acknowledged)  # journaled, the answer lost

    # Every client converges to the server's version and world.
    assert served["version"] == journal["version"]
    print()
    for client in clients:
        final = client.last_stats()
        assert (final["version"], final["digest"]) == (served["version"], served["digest"]), (
            f"{client.name} ended at version {final['version']}"
        )
        lost = [e["time"] for e in client.kinds("scene-lost")]
        back = [e["time"] for e in client.kinds("scene-reconnected")]
        assert lost and back and killed <= lost[0] < relaunched <= back[-1], (client.name, lost)
        stats = client.kinds("stats")
        converged = next(e["time"] for e in stats if e["stats"]["version"] == served["version"])
        decoded_while_down = frames_between(stats, killed, relaunched)
        assert decoded_while_down > 0, f"{client.name}'s video stopped with the server"
        departures = [e for e in client.kinds("participant-left") if e["time"] < edits_done]
        assert not departures, f"{client.name} lost people while the server was down"
        print(f"{client.name}: noticed the loss after {lost[0] - killed:.2f} s, reconnected "
              f"{back[-1] - relaunched:.2f} s after the relaunch "
              f"({back[-1] - trial.server_answered:+.2f} s after it answered), at version "
              f"{served['version']} "
              f"{converged - edits_done:+.2f} s after the last acknowledgement; "
              f"{decoded_while_down} frames decoded while the server was down")  # fmt: skip
    print(
        f"edits: {len(acknowledged)} acknowledged ({acked_before_kill} before the kill, "
        f"{burst['retries']} retries while down), {unacknowledged} journaled but unanswered; "
        f"server down {relaunched - killed:.2f} s before its relaunch; "
        f"world version {served['version']}"
    )
