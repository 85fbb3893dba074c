"""Scenario 1: room hopping across hosts.

Anne stands in B and Bert in D, each on a host of their own; Cora walks from A through B, C
and D and back into C. Radius 6 m in 10 m rooms, so each host's groups are known from the
geometry: Anne's host never needs C or D, Bert's never A or B.

Membership is checked as a host sees it: a watcher socket on each host, bound to the room ports
and joined to nothing, hears every group the host is a member of (IP_MULTICAST_ALL is left on).
Every datagram it hears must fall inside a membership window of that host's client, taken from
the client's own join and leave events.
"""

from __future__ import annotations

import pytest
from trial import agent_result, ssrc_names, wait_for

from tests.processes import stop

pytestmark = [pytest.mark.system, pytest.mark.slow]

RADIUS = "6"
STAND_S = 240.0  # outlasts cora's walk on a loaded machine: anne, bert and the watchers are
# stopped once she is done
SLACK_S = 0.25  # event times are logged once per step; a step is ~10 ms, scheduling adds more
JOIN_LAG_TARGET_S = 0.3


def membership_windows(events: list[dict], end: float) -> dict[str, list[tuple[float, float]]]:
    """Per group, the intervals between a joined-group event and its left-group event."""
    opened: dict[str, float] = {}
    windows: dict[str, list[tuple[float, float]]] = {}
    for event in events:
        if event["kind"] == "joined-group":
            opened.setdefault(event["group"], event["time"])
        elif event["kind"] == "left-group" and event["group"] in opened:
            windows.setdefault(event["group"], []).append((opened.pop(event["group"]),
                                                           event["time"]))  # fmt: skip
    for group, start in opened.items():
        windows.setdefault(group, []).append((start, end))
    return windows


def outside(times: list[float], windows: list[tuple[float, float]]) -> list[float]:
    return [t for t in times if not any(a - SLACK_S <= t <= b + SLACK_S for a, b in windows)]


def crossing_lag(events: list[dict], ssrc: int, crossed: float) -> float:
    """Time from crossing to `ssrc`'s first decoded frame: zero if a frame decoded before the
    crossing was still showing (pre-join), else until the first one after it."""
    showing = False
    for event in events:
        if event["time"] > crossed:
            break
        if event.get("ssrc") == ssrc and event["kind"] == "first-frame":
            showing = True
        elif event.get("ssrc") == ssrc and event["kind"] == "participant-left":
            showing = False
    if showing:
        return 0.0
    later = [e["time"] for e in events if e["kind"] == "first-frame" and e.get("ssrc") == ssrc
             and e["time"] > crossed]  # fmt: skip
    return later[0] - crossed if later else float("inf")


def join_to_frame(events: list[dict], ssrc: int, group: str, crossed: float) -> float:
    """From the last join of `group` before the crossing to `ssrc`'s next first frame: the
    latency pre-join hides (IGMP join, the next video frame, decoding)."""
    joins = [e["time"] for e in events if e["kind"] == "joined-group" and e["group"] == group
             and e["time"] <= crossed]  # fmt: skip
    frames = [e["time"] for e in events if e["kind"] == "first-frame" and e.get("ssrc") == ssrc
              and joins and e["time"] >= joins[-1]]  # fmt: skip
    return frames[0] - joins[-1] if frames else float("inf")


def test_room_hopping_across_hosts(trial):

    _, anne_host, bert_host, cora_host = trial.lab.hosts
    channels = trial.room_channels()
    groups = {name: group for name, (group, _) in channels.items()}
    ports = sorted({port + k for _, port in channels.values() for k in range(6)})
    watchers = {h.namespace: trial.start_agent(h, "watch", str(STAND_S), *map(str, ports))
                for h in (anne_host, bert_host, cora_host)}  # fmt: skip
    for process in watchers.values():
        assert "ready" in process.stdout.readline()
    extra = ("--radius", RADIUS, "--no-audio")
    anne = trial.start_client(anne_host, "anne", [{"wait": STAND_S}], *extra, room="B")
    bert = trial.start_client(bert_host, "bert", [{"wait": STAND_S}], *extra, room="D")
    up = wait_for(lambda: anne.kinds("stats") and bert.kinds("stats"), 60)
    assert up, "anne and bert did not start"  # before cora sets off, so they are there to see
    walk = [{"wait": 4}, {"goto": [38, 3]}, {"wait": 1}, {"goto": [25, 3]}, {"wait": 1}]
    cora = trial.start_client(cora_host, "cora", walk, *extra, room="A")
    cora.finish()
    for client in (anne, bert):
        stop(client.process)  # SIGTERM ends a headless client cleanly (exit 0)
        client.finish()
    for process in watchers.values():
        process.terminate()  # a watcher stops on SIGTERM and reports what it heard
    watched = {name: agent_result(p) for name, p in watchers.items()}
    heard = {name: w["heard"] for name, w in watched.items()}
    clients = {anne_host.namespace: anne, bert_host.namespace: bert, cora_host.namespace: cora}

    # Membership as each host sees it.
    print()
    for namespace, client in clients.items():
        events = client.read_events()
        windows = membership_windows(events, events[-1]["time"])
        for group, times in heard[namespace].items():
            stray = outside(times, windows.get(group, []))
            assert not stray, (f"{client.name}'s host heard {group} outside its membership: "
                               f"{stray} from {watched[namespace]['senders'][group]}")  # fmt: skip
        summary = {room: len(heard[namespace].get(g, [])) for room, g in groups.items()}
        print(
            f"{client.name}'s host: datagrams heard per room group {summary}; "
            f"member of {sorted(r for r, g in groups.items() if g in windows)}"
        )
    never = {"anne": {"C", "D"}, "bert": {"A", "B"}}
    for namespace, client in clients.items():
        for room in never.get(client.name, ()):
            assert groups[room] not in heard[namespace], f"{client.name}'s host heard {room}"
            others = [heard[n].get(groups[room], []) for n in heard if n != namespace]
            assert any(others), f"nobody sent on {room}: the check above would prove nothing"

    # Join lag: crossing a portal -> first decoded frame of the person in the new room.
    names = {name: ssrc for ssrc, name in ssrc_names(cora).items()}
    events = cora.read_events()
    entered = [(e["time"], e["name"]) for e in events if e["kind"] == "entered-room"]
    assert [name for _, name in entered] == ["B", "C", "D", "C"]
    lags = []
    for person, room in (("anne", "B"), ("bert", "D")):
        crossed = next(t for t, name in entered if name == room)
        lag = crossing_lag(events, names[person], crossed)
        raw = join_to_frame(events, names[person], groups[room], crossed)
        lags.append(lag)
        print(
            f"into {room}: join lag {lag * 1000:.0f} ms (pre-join); group join -> first frame "
            f"of {person} {raw * 1000:.0f} ms"
        )
    assert max(lags) < JOIN_LAG_TARGET_S
