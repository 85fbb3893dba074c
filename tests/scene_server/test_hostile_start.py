"""cuvr-scene-server started carelessly: a broken world among good ones, a taken or impossible
address, a state file that is not a database."""

import json
import signal
import socket
import subprocess
import sys
import urllib.request

import numpy as np

from protocol import scene
from tests.scene_server.conftest import REPO, free_port, gallery_world, launch
from worlds.model import NO_INDEX
from worlds.usd_store import save_world


def start(*flags: object) -> subprocess.CompletedProcess:
    command = [sys.executable, "-m", "tools.server_cli", "--mcast-if", "127.0.0.1", *flags]
    return subprocess.run(list(map(str, command)), cwd=REPO, capture_output=True, text=True,
                          timeout=60)  # fmt: skip


def assert_one_line(result: subprocess.CompletedProcess, *words: str) -> None:
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    assert lines[-1].startswith("cuvr-scene-server: "), result.stderr
    assert all(w in lines[-1] for w in words), lines[-1]
    assert not any(line.startswith("cuvr-scene-server") for line in lines[:-1]), result.stderr


def test_a_broken_world_is_named_and_the_good_ones_served(gallery_dir, server_process):
    (gallery_dir / "broken.usda").write_bytes(b"#usda 1.0\n(\nnot a world\x00")
    server = server_process(gallery_dir)
    with urllib.request.urlopen(f"{server.url}/worlds", timeout=10) as reply:
        served = [w["id"] for w in json.load(reply)["worlds"]]
    assert served == ["gallery"]
    events = [json.loads(line) for line in server.log.read_text().splitlines()]
    skipped = [e for e in events if e["event"] == "world skipped"]
    assert [e["path"] for e in skipped] == [str(gallery_dir / "broken.usda")]
    assert skipped[0]["level"] == "warning" and "broken.usda" in skipped[0]["reason"]


def test_a_taken_port_is_one_line(gallery_dir, tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        result = start("--worlds", gallery_dir, "--state", tmp_path / "s.sqlite",
                       "--listen", f"127.0.0.1:{port}")  # fmt: skip
    assert_one_line(result, f"127.0.0.1:{port}", "--listen")
    assert '"event": "listening"' not in result.stderr


def test_an_impossible_port_is_one_line(gallery_dir, tmp_path):
    for port in (99999, -1):
        result = start("--worlds", gallery_dir, "--state", tmp_path / "s.sqlite",
                       "--listen", f"127.0.0.1:{port}")  # fmt: skip
        assert_one_line(result, str(port), "0..65535")


def test_a_state_file_that_is_not_a_database_is_one_line(gallery_dir, tmp_path):
    (tmp_path / "notes.sqlite").write_text("my notes, not a database")
    (tmp_path / "folder.sqlite").mkdir()
    for state in ("notes.sqlite", "folder.sqlite"):
        result = start("--worlds", gallery_dir, "--state", tmp_path / state)
        assert_one_line(result, state, "--state")
    assert (tmp_path / "notes.sqlite").read_text() == "my notes, not a database"


def test_nonsense_flags_and_a_binary_config_are_one_line(gallery_dir, tmp_path):
    (tmp_path / "binary.toml").write_bytes(b"\xff\xfe\x00 not text")
    state = ("--state", tmp_path / "s.sqlite")
    cases = {
        "throttle nan": ("--worlds", gallery_dir, *state, "--throttle", "nan"),
        "throttle -5": ("--worlds", gallery_dir, *state, "--throttle=-5"),
        "'garbage' is not an IPv4 address": ("--worlds", gallery_dir, *state,
                                             "--mcast-if", "garbage"),
        "binary.toml": ("--config", tmp_path / "binary.toml"),
        # Found by review: errno lines that named no setting.
        "multicast interface 10.9.9.9: cannot send from it": (
            "--worlds", gallery_dir, *state, "--mcast-if", "10.9.9.9"),
        "is a file); give --state a path in a folder": (
            "--worlds", gallery_dir, "--state", tmp_path / "binary.toml" / "s.sqlite"),
    }  # fmt: skip
    for words, flags in cases.items():
        assert_one_line(start(*flags), words)


def test_ctrl_c_while_loading_the_worlds_is_one_line_and_the_state_survives(tmp_path):
    worlds = tmp_path / "worlds"
    for i in range(12):  # loading a dozen takes a few tenths of a second
        save_world(gallery_world(f"g{i:02d}", base_group=f"239.255.{i + 1}.0"),
                   worlds / f"g{i:02d}.usda")  # fmt: skip
    flags = ("--worlds", worlds, "--state", tmp_path / "s.sqlite", "--listen", "127.0.0.1:0")
    command = [sys.executable, "-m", "tools.server_cli", "--mcast-if", "127.0.0.1", *flags]
    process = subprocess.Popen(list(map(str, command)), cwd=REPO, stderr=subprocess.PIPE,
                               text=True)  # fmt: skip
    for line in process.stderr:
        if '"world loaded"' in line:
            process.send_signal(signal.SIGINT)
            break
    try:
        _, rest = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        raise AssertionError(f"still running after Ctrl-C: {process.communicate()[1]}") from None
    # On a busy machine this test may read the first line late, when loading is over: then
    # the signal is held until serving starts, and stops the server gracefully.
    last = rest.strip().splitlines()[-1]
    assert "Traceback" not in rest
    if process.returncode == 130:
        assert last == "cuvr-scene-server: interrupted while loading the worlds"
    else:
        assert process.returncode == 0 and json.loads(last)["event"] == "stopped", rest
    port = free_port()
    log = tmp_path / "again.log"
    again = launch([*map(str, command[:-1]), f"127.0.0.1:{port}"], port, log)
    try:
        with urllib.request.urlopen(f"{again.url}/worlds", timeout=10) as reply:
            served = json.load(reply)["worlds"]
        assert sorted(w["id"] for w in served) == [f"g{i:02d}" for i in range(12)]
    finally:
        again.kill(signal.SIGTERM)


def test_a_damaged_world_is_skipped_not_a_crash(gallery_dir, server_process):
    damaged = gallery_world("damaged")
    vertices = damaged.vertices.copy()
    vertices["x"][0] = np.nan  # loads (USD keeps NaN) but cannot be compiled
    save_world(damaged.with_changes(vertices=vertices), gallery_dir / "damaged.usda",
               geometry=False)  # fmt: skip
    server = server_process(gallery_dir)
    with urllib.request.urlopen(f"{server.url}/worlds", timeout=10) as reply:
        assert [w["id"] for w in json.load(reply)["worlds"]] == ["gallery"]
    events = [json.loads(line) for line in server.log.read_text().splitlines()]
    (skipped,) = [e for e in events if e["event"] == "world skipped"]
    assert "damaged.usda: is damaged" in skipped["reason"] and "nan" in skipped["reason"]


def test_a_multicast_range_too_narrow_for_the_rooms_is_one_line(gallery_dir, server_process):
    world = gallery_world()
    used = {int(c) for c in world.rooms["channel"] if c != NO_INDEX}
    channels = len({(world.channels[c].group, world.channels[c].port) for c in used})
    needed = channels + 1  # and the world's update group
    narrow = "239.255.1.0/29"  # 6 groups: the 8 addresses but network and broadcast
    assert needed > 6, "the gallery no longer needs more than a /29 holds"
    state = gallery_dir.parent / "state.sqlite"
    flags = ("--worlds", gallery_dir, "--state", state, "--listen", "127.0.0.1:0")
    words = ("'gallery'", f"{len(world.rooms)} rooms on {channels} channels",
             f"need {needed} multicast groups", f"{narrow} holds 6", "--mcast-range")  # fmt: skip
    assert_one_line(start(*flags, "--mcast-range", narrow), *words)
    # Served once from a wide range, the allocations it made must not let a restart serve
    # groups outside the narrow one.
    server_process(gallery_dir, "--mcast-range", "239.255.1.0/24", state=state).kill(signal.SIGTERM)
    assert_one_line(start(*flags, "--mcast-range", narrow), *words)


def _room_channels(server, world: str) -> list[tuple[str, int]]:
    with urllib.request.urlopen(f"{server.url}/worlds/{world}", timeout=10) as reply:
        manifest = scene.decode_manifest(reply.read())
    return [(r.channel.group, r.channel.port) for r in manifest.rooms]


def test_a_world_whose_file_is_gone_keeps_its_groups_and_they_count_at_start(
    gallery_dir, server_process, tmp_path
):
    tiny = "239.255.1.0/28"  # 14 groups: the gallery's six rooms and update group, and a twin's
    state, aside = tmp_path / "state.sqlite", tmp_path / "aside"
    twin = gallery_world("twin")
    held = len(twin.channels) + 1
    save_world(twin, gallery_dir / "twin.usda")
    flags = ("--mcast-range", tiny)
    first = server_process(gallery_dir, *flags, state=state)
    before = _room_channels(first, "twin")
    first.kill(signal.SIGTERM)
    aside.mkdir()
    for part in gallery_dir.glob("twin.*"):
        part.rename(aside / part.name)
    server_process(gallery_dir, *flags, state=state).kill(signal.SIGTERM)  # the gallery alone
    # A new world would fit the range beside the gallery, were the twin's groups not kept.
    save_world(gallery_world("other"), gallery_dir / "other.usda")
    refused = start("--worlds", gallery_dir, "--state", state, "--listen", "127.0.0.1:0", *flags)
    assert_one_line(refused, "'other'", f"{tiny} holds 14", f"{held} of them kept for worlds "
                    "not served now", "--mcast-range")  # fmt: skip
    for part in gallery_dir.glob("other.*"):
        part.unlink()
    for part in aside.iterdir():
        part.rename(gallery_dir / part.name)
    back = server_process(gallery_dir, *flags, state=state)
    assert _room_channels(back, "twin") == before
