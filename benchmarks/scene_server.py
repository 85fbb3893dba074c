"""Scene server: progressive vs plain download, edit fan-out to 1,000 streams, chunk GETs vs nginx.

    .venv/bin/python benchmarks/scene_server.py [--throttle BYTES_PER_S] [--clients N] [--rounds R]

1. Time to the first complete view of Freedoom2 MAP12 from its first spawn, over the same
   throttled link (`--throttle`: the server paces every body it sends, manifest, stream
   frame, `world.usdc` and chunk, at that rate; the manifest goes gzipped, as clients take it):
   - progressive: the manifest (nothing streams before it), then the WebSocket stream from
     the manifest's first spawn, until the complete view has arrived, measured two ways (see
     CompleteView): `view`, the frame client.render draws facing the spawn's way (exactly the
     texture levels it samples, found by inverting each level's texels and re-rendering), and
     `panorama`, facing anywhere (every visible room's textures down to the level its
     distance needs);
   - plain: the server's `world.usdc` download, then every texture's full-size level, one by
     one (the .usdc names its textures by path and holds none). A plain server would serve
     those by path, so the plain side is not charged the manifest it here takes their ids from.
   Two floors: the complete view's bytes over the link rate, and those plus the manifest's.
   A check: the frame a client draws from the chunks held when the view was complete
   (assembled and compiled as client.net.assembly does) against the whole world's, in pixels.
2. N stream clients on loopback (a small world, every client fully loaded): time from an
   edit's POST to each client's receipt of its signed update, p50 and p99 over all clients
   and edits; the server's resident memory per connected client.
3. Chunk GET throughput over loopback with 32 concurrent keep-alive connections: our server
   against Debian's nginx serving the same chunk files statically (one worker each), both up
   side by side, rounds alternating. The load generator is aiohttp in this process, so on a
   small machine it may be what limits the faster server.
Medians over `--rounds` repetitions where a measurement is repeated.
"""

from __future__ import annotations

import argparse
import asyncio
import gzip
import math
import random
import resource
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import aiohttp
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from client.net.assembly import assemble_partial  # noqa: E402
from client.render.kernels import mip_level  # noqa: E402
from client.render.renderer import TEXELS_PER_METRE, Renderer, camera_in_room  # noqa: E402
from protocol import scene  # noqa: E402
from protocol.edit_batch import encode_batch  # noqa: E402
from scene_server.schedule import view_angles, visible_rooms  # noqa: E402
from worlds.builder import RoomSpec, build_world, spawn  # noqa: E402
from worlds.compiled import compile_world  # noqa: E402
from worlds.usd_store import load_textures, load_world, save_world  # noqa: E402

FREEDOOM2 = Path("/usr/share/games/doom/freedoom2.wad")
TOKEN = "bench-token"
GET_CONCURRENCY = 32
GET_SECONDS = 5.0
VIEW_WIDTH, VIEW_HEIGHT, VIEW_FOV_DEGREES = 640, 480, 90.0  # the client's window and view


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(folder: Path, worlds: Path, *flags: str) -> tuple[subprocess.Popen, str]:
    port = free_port()
    config = folder / f"server-{port}.toml"
    config.write_text(
        f'worlds_dir = "{worlds}"\nstate_path = "state-{port}.sqlite"\n'
        f'listen = "127.0.0.1:{port}"\nnetwork = "239.255.160.0/20"\n'
        f'tokens = [{{ token = "{TOKEN}", role = "editor" }}]\n'
        "[limits]\nmax_connections = 4096\nmax_connections_per_peer = 4096\n"
        "requests_per_second = 1e9\nrequest_burst = 1e9\n"
    )
    log = (folder / f"server-{port}.log").open("wb")
    process = subprocess.Popen(
        [sys.executable, "-m", "tools.server_cli", "--config", str(config), *flags],
        cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    wait_until_up(f"{url}/healthz", process)
    return process, url


def wait_until_up(url: str, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise SystemExit(f"server exited with {process.returncode}")
        try:
            with urllib.request.urlopen(url, timeout=1):
                return
        except OSError:
            time.sleep(0.1)
    raise SystemExit(f"{url} did not come up")


def stop(process: subprocess.Popen) -> None:
    process.send_signal(signal.SIGTERM)
    process.wait(timeout=30)


def rss_bytes(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError("no VmRSS")


# -- 1. time to first complete view ----------------------------------------------------------


def import_map12(folder: Path) -> Path:
    worlds = folder / "doom"
    subprocess.run(
        [sys.executable, "-m", "tools.world_cli", "import-doom", str(FREEDOOM2), "MAP12",
         "-o", str(worlds / "map12.usdc")],
        cwd=REPO, check=True, capture_output=True,
    )  # fmt: skip
    return worlds


def needed_level(distance: float) -> int:
    """The finest mip level client.render samples on a surface `distance` metres away, over
    every facing (at the view's edge its depth is distance * cos(FOV / 2))."""
    half_fov = math.radians(VIEW_FOV_DEGREES) / 2
    focal = (VIEW_WIDTH / 2) / math.tan(half_fov)
    footprint = distance * math.cos(half_fov) * TEXELS_PER_METRE / focal
    return int(mip_level(0, 64, footprint))


# A chunk id, or (texture index, level): that texture at that level or any finer one.
Wanted = str | tuple[int, int]


def textures_of(manifest: scene.Manifest) -> dict[str, list[int]]:
    """Per mip chunk id, the textures (manifest indices) it is a level of."""
    found: dict[str, list[int]] = {}
    for texture, entry in enumerate(manifest.textures):
        for index in entry.levels:
            found.setdefault(manifest.chunks[index].id, []).append(texture)
    return found


def satisfied(textures: dict[str, list[int]], ref: scene.ChunkRef) -> set[Wanted]:
    """What holding the chunk `ref` satisfies (`textures`: from textures_of)."""
    met: set[Wanted] = {ref.id}
    for texture in textures.get(ref.id, ()):
        met.update((texture, level) for level in range(ref.level, scene.MAX_LEVELS))
    return met


class CompleteView:
    """What a client needs for its first complete view from a spawn point, two ways:
    `panorama`, facing anywhere (every room visible from the spot, and each of their textures
    at the finest level the renderer samples at the nearest of those rooms), and `view`, the
    frame the renderer draws facing the spawn's way (the geometry and exhibits of the rooms its
    columns' rays reach, and each texture the frame samples at the finest level it samples,
    found by inverting texels). Coarser levels are not needed: a client reduces them from the
    finer one, to the texel (test_a_client_holding_a_coarse_level_draws_it_at_full_scale)."""

    def __init__(self, manifest: scene.Manifest, world_path: Path) -> None:
        self.manifest = manifest
        self.spawn = manifest.spawns[0]
        world = load_world(world_path)
        self.compiled = compile_world(world, load_textures(world, world_path))
        self.rooms = visible_rooms(self.compiled, self.spawn.x, self.spawn.y)
        columns = view_angles(self.spawn.yaw, math.radians(VIEW_FOV_DEGREES) / 2, VIEW_WIDTH)
        self.framed = visible_rooms(self.compiled, self.spawn.x, self.spawn.y, columns)
        self.refs = {c.id: c for c in manifest.chunks}

    def size(self, wanted: set[Wanted]) -> int:
        return sum(self.refs[w].size if isinstance(w, str) else self._chunk(*w).size
                   for w in wanted)  # fmt: skip

    def _chunk(self, texture: int, level: int) -> scene.ChunkRef:
        """A texture's chunk at `level` or, if it has fewer levels, its coarsest (as the
        renderer clamps)."""
        refs = [self.manifest.chunks[c] for c in self.manifest.textures[texture].levels]
        return min(refs, key=lambda r: (r.level < level, abs(r.level - level)))

    def _base(self, rooms: set[int]) -> set[Wanted]:
        ids = {c.id for c in self.manifest.chunks if c.kind == scene.ChunkKind.WORLD}
        for room in rooms:
            ids.update(c.id for c in self.manifest.room_chunks(room)
                       if c.kind != scene.ChunkKind.TEXTURE_MIP)  # fmt: skip
        return ids

    def _levels(self, finest: dict[int, int]) -> set[Wanted]:
        return {(t, self._chunk(t, level).level) for t, level in finest.items()
                if self.manifest.textures[t].levels}  # fmt: skip

    def panorama(self) -> set[Wanted]:
        finest: dict[int, int] = {}
        for room in self.rooms:
            xmin, ymin, xmax, ymax = self.compiled.room_bounds[room]
            gap_x = max(xmin - self.spawn.x, self.spawn.x - xmax, 0.0)
            gap_y = max(ymin - self.spawn.y, self.spawn.y - ymax, 0.0)
            level = needed_level(math.hypot(gap_x, gap_y))
            for texture in self.manifest.rooms[room].textures:
                finest[texture] = min(level, finest.get(texture, level))
        return self._base(self.rooms) | self._levels(finest)

    def view(self) -> set[Wanted]:
        finest: dict[int, int] = {}
        for texture, level in sampled_levels(self.compiled, self.spawn.x, self.spawn.y,
                                             self.spawn.yaw):  # fmt: skip
            finest[texture] = min(level, finest.get(texture, level))
        return self._base(self.framed) | self._levels(finest)


def render_view(renderer: Renderer, compiled, x: float, y: float, yaw: float) -> np.ndarray:
    out = np.zeros((VIEW_HEIGHT, VIEW_WIDTH, 3), np.uint8)
    renderer.render(compiled, camera_in_room(compiled, x, y, yaw), out=out)
    return out


def pixels_off(manifest: scene.Manifest, held: dict[str, bytes], full) -> int:
    """Pixels in which the frame a client draws from `held` (assembled and compiled as
    client.net.assembly does) differs from the full world's frame, from the first spawn."""
    assembled = assemble_partial(manifest, held)
    if assembled is None:
        return VIEW_WIDTH * VIEW_HEIGHT
    spawn = manifest.spawns[0]
    partial = compile_world(assembled.world, assembled.textures)
    renderer = Renderer(VIEW_WIDTH, VIEW_HEIGHT)
    ours = render_view(renderer, partial, spawn.x, spawn.y, spawn.yaw)
    theirs = render_view(renderer, full, spawn.x, spawn.y, spawn.yaw)
    return int(np.any(ours != theirs, axis=2).sum())


def sampled_levels(compiled, x: float, y: float, yaw: float) -> set[tuple[int, int]]:
    """(texture, level) pairs the renderer samples for the view from (x, y) facing `yaw`."""
    renderer = Renderer(VIEW_WIDTH, VIEW_HEIGHT)
    texels = renderer.tables_for(compiled).atlas[0]
    rows = compiled.mips.levels

    def frame() -> np.ndarray:
        return render_view(renderer, compiled, x, y, yaw)

    reference = frame()

    def changes(levels: range) -> bool:
        spans = [slice(int(rows["offset"][r]), int(rows["offset"][r] + rows["width"][r]
                 * rows["height"][r])) for r in levels]  # fmt: skip
        saved = [texels[span].copy() for span in spans]
        for span in spans:
            texels[span] = 255 - texels[span]
        changed = not np.array_equal(frame(), reference)
        for span, values in zip(spans, saved, strict=True):
            texels[span] = values
        return changed

    found = set()
    for texture, (first, count) in enumerate(
        zip(compiled.mips.first_level, compiled.mips.level_count, strict=True)
    ):
        if changes(range(first, first + count)):
            found.update(
                (texture, lv) for lv in range(count) if changes(range(first + lv, first + lv + 1))
            )
    return found


async def fetch_manifest(url: str, world: str) -> tuple[scene.Manifest, int, int]:
    """The manifest as a client gets it (gzip), with its wire and raw sizes."""
    headers = {"Accept-Encoding": "gzip"}
    async with (
        aiohttp.ClientSession(auto_decompress=False) as session,
        session.get(f"{url}/worlds/{world}", headers=headers) as reply,
    ):
        wire = await reply.read()
        zipped = reply.headers.get("Content-Encoding") == "gzip"
    raw = gzip.decompress(wire) if zipped else bytes(wire)
    return scene.decode_manifest(raw), len(wire), len(raw)


def spawn_pose(manifest: scene.Manifest) -> scene.PoseUpdate:
    s = manifest.spawns[0]
    return scene.PoseUpdate(s.x, s.y, s.z, s.yaw, math.radians(VIEW_FOV_DEGREES), s.room)


async def progressive_view(
    url: str, world: str, wanted: dict[str, set[Wanted]]
) -> tuple[dict[str, tuple[float, int]], dict[str, bytes]]:
    """Per wanted set: when manifest and stream had delivered all of it, and the bytes sent;
    and the chunks held when the first set (the view) was complete."""
    start = time.perf_counter()
    manifest, received, _ = await fetch_manifest(url, world)
    missing = {name: set(ids) for name, ids in wanted.items()}
    textures = textures_of(manifest)
    complete: dict[str, tuple[float, int]] = {}
    held: dict[str, bytes] = {}
    held_at_view: dict[str, bytes] = {}
    stream = f"{url}/worlds/{world}/stream"
    async with aiohttp.ClientSession() as session, session.ws_connect(stream, max_msg_size=0) as ws:
        await ws.send_str(scene.encode_text_frame(scene.Hello(world)))
        await ws.send_str(scene.encode_text_frame(spawn_pose(manifest)))
        async for message in ws:
            frame = scene.decode_server_frame(message.data)
            if not isinstance(frame, scene.Chunk):
                continue
            received += frame.ref.size
            held[frame.ref.id] = frame.data
            met = satisfied(textures, frame.ref)
            for name, ids in missing.items():
                ids -= met
                if not ids and name not in complete:
                    complete[name] = (time.perf_counter() - start, received)
                    held_at_view = held_at_view or dict(held)
            if len(complete) == len(wanted):
                return complete, held_at_view
    raise RuntimeError("stream ended before the view was complete")


async def plain_view(url: str, world: str, textures: list[str]) -> tuple[float, int, float, int]:
    """The .usdc download then the full-size textures: total time and bytes, usdc's alone."""
    start = time.perf_counter()
    async with aiohttp.ClientSession() as session:
        async with session.get(f"{url}/worlds/{world}/world.usdc") as reply:
            usdc = len(await reply.read())
        usdc_time = time.perf_counter() - start
        received = usdc
        for chunk_id in textures:
            async with session.get(f"{url}/chunks/{chunk_id}") as reply:
                received += len(await reply.read())
    return time.perf_counter() - start, received, usdc_time, usdc


def first_view(folder: Path, worlds: Path, rate: float, rounds: int) -> dict[str, float]:
    process, url = start_server(folder, worlds, "--throttle", str(rate))
    try:
        manifest, manifest_wire, raw = asyncio.run(fetch_manifest(url, "map12"))
        urllib.request.urlopen(f"{url}/worlds/map12/world.usdc").read()  # build the file once
        complete = CompleteView(manifest, worlds / "map12.usdc")
        wanted = {"view": complete.view(), "panorama": complete.panorama()}
        textures = [c.id for c in manifest.chunks
                    if c.kind == scene.ChunkKind.TEXTURE_MIP and c.level == 0]  # fmt: skip
        streams, plain = [], []
        for _ in range(rounds):
            timings, held = asyncio.run(progressive_view(url, "map12", wanted))
            streams.append(timings)
            plain.append(asyncio.run(plain_view(url, "map12", textures)))
    finally:
        stop(process)
    differing = pixels_off(manifest, held, complete.compiled)
    slow, slow_bytes, usdc_time, usdc_bytes = _median(plain)
    total = sum(c.size for c in manifest.chunks)
    print(f"MAP12 at {rate / 1e6:.2f} MB/s: {len(manifest.rooms)} rooms, {len(manifest.chunks)} "
          f"chunks ({total / 1e6:.2f} MB), manifest {raw / 1e6:.2f} MB ({manifest_wire / 1e6:.2f}"
          f" MB gzip on the wire), {len(complete.rooms)} rooms visible from the first spawn; "
          f"medians of {rounds}")  # fmt: skip
    print(f"  plain download (usdc + {len(textures)} full-size textures) {slow:.2f} s "
          f"({slow_bytes / 1e6:.2f} MB; its bytes alone at the link rate take "
          f"{slow_bytes / rate:.2f} s); the usdc alone {usdc_time:.2f} s "
          f"({usdc_bytes / 1e6:.2f} MB)")  # fmt: skip
    print(
        f"  the frame a client draws from what it held when the view was complete differs "
        f"from the whole world's in {differing} of {VIEW_WIDTH * VIEW_HEIGHT} pixels"
    )
    result = {"plain": slow, "plain_bytes": slow_bytes / rate, "usdc": usdc_time,
              "pixels_off": differing}  # fmt: skip
    for name, ids in wanted.items():
        fast, fast_bytes = _median([run[name] for run in streams])
        floor = complete.size(ids) / rate
        with_manifest = floor + manifest_wire / rate
        print(f"  {name}: {len(ids)} chunks, {complete.size(ids) / 1e6:.2f} MB, floor {floor:.2f}"
              f" s, {with_manifest:.2f} s with the manifest; progressive (manifest + stream) "
              f"complete at {fast:.2f} s ({fast_bytes / 1e6:.2f} MB sent): {fast / slow:.3f} of "
              f"plain, {fast / usdc_time:.3f} of the usdc alone, {fast / floor:.2f} of the floor, "
              f"{fast / with_manifest:.2f} of the floor with the manifest")  # fmt: skip
        result[name], result[f"{name}_floor"] = fast, floor
        result[f"{name}_floor_manifest"] = with_manifest
    return result


def _median(samples: list[tuple]) -> tuple:
    return sorted(samples)[len(samples) // 2]


# -- 2. edit fan-out -------------------------------------------------------------------------


def fan_out_world(folder: Path) -> Path:
    rooms = [
        RoomSpec(f"r{i}_{j}", [(4 * i, 4 * j), (4 * i + 4, 4 * j), (4 * i + 4, 4 * j + 4),
                               (4 * i, 4 * j + 4)])
        for i in range(4) for j in range(4)
    ]  # fmt: skip
    worlds = folder / "grid"
    save_world(build_world(rooms, [spawn(2.0, 2.0)], name="grid"), worlds / "grid.usda")
    return worlds


class Listener:
    """One stream client: when each update frame arrived (verified afterwards, so one
    process playing a thousand clients does not count its own signature checks)."""

    def __init__(self) -> None:
        self.loaded = asyncio.Event()
        self.frames: list[tuple[float, bytes]] = []

    def arrivals(self, key) -> dict[int, float]:
        return {scene.decode_update(data, key).seq: at for at, data in self.frames}


async def listen(session, url: str, listener: Listener) -> None:
    async with session.ws_connect(f"{url}/worlds/grid/stream", max_msg_size=0) as ws:
        await ws.send_str(scene.encode_text_frame(scene.Hello("grid")))
        await ws.send_str(scene.encode_text_frame(scene.PoseUpdate(2.0, 2.0, 0.0, 0.0, 1.5)))
        async for message in ws:
            if message.type != aiohttp.WSMsgType.BINARY:
                listener.loaded.set()
                continue
            if message.data[0] == 2:  # an update frame
                listener.frames.append((time.perf_counter(), message.data[1:]))


async def fan_out(url: str, clients: int, edits: int, pid: int) -> dict[str, float]:
    connector = aiohttp.TCPConnector(limit=0)
    async with aiohttp.ClientSession(connector=connector) as session:
        async with session.get(f"{url}/worlds/grid") as reply:
            manifest = scene.decode_manifest(await reply.read())
        key = scene.public_key_from_hex(manifest.server_key)
        before = rss_bytes(pid)
        listeners = [Listener() for _ in range(clients)]
        tasks = []
        for listener in listeners:
            tasks.append(asyncio.create_task(listen(session, url, listener)))
            await asyncio.sleep(0.002)
        await asyncio.wait_for(asyncio.gather(*(w.loaded.wait() for w in listeners)), 300)
        per_client = (rss_bytes(pid) - before) / clients
        sent, acked = {}, []
        for seq in range(1, edits + 1):
            sent[seq] = time.perf_counter()
            body = encode_batch([scene.SetHeights(0, 0.0, 3.0 + seq / 100)])
            headers = {"Authorization": f"Bearer {TOKEN}"}
            async with session.post(
                f"{url}/worlds/grid/edits", data=body, headers=headers
            ) as reply:
                assert reply.status == 200, await reply.text()
            acked.append(time.perf_counter() - sent[seq])
            deadline = time.perf_counter() + 30
            while any(len(w.frames) < seq for w in listeners) and time.perf_counter() < deadline:
                await asyncio.sleep(0.005)
            await asyncio.sleep(0.2)
        for task in tasks:
            task.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    arrivals = [w.arrivals(key) for w in listeners]
    latencies = [got[seq] - at for got in arrivals for seq, at in sent.items() if seq in got]
    lost = clients * edits - len(latencies)
    p50, p99 = np.percentile(latencies, [50, 99]) * 1000
    ack = np.median(acked) * 1000
    print(f"{clients} streams, {edits} edits: edit acknowledged p50 {ack:.1f} ms; fan-out "
          f"(POST to receipt) p50 {p50:.1f} ms, p99 {p99:.1f} ms, {lost} missed; "
          f"server memory {per_client / 1024:.1f} KiB per client")  # fmt: skip
    return {"p50": p50, "p99": p99, "per_client": per_client}


# -- 3. chunk GETs vs nginx ------------------------------------------------------------------


NGINX_CONF = """
worker_processes 1;
daemon off;
pid {folder}/nginx.pid;
error_log {folder}/nginx-error.log;
events {{ worker_connections 1024; }}
http {{
    access_log off;
    sendfile on;
    keepalive_requests 1000000;
    server {{
        listen 127.0.0.1:{port};
        location /chunks/ {{
            alias {chunks}/;
            default_type application/octet-stream;
            add_header Cache-Control "public, max-age=31536000, immutable";
        }}
    }}
}}
"""


async def hammer(base: str, ids: list[str], seconds: float) -> tuple[float, float]:
    done = 0
    received = 0
    stop_at = time.perf_counter() + seconds
    rng = random.Random(12)

    async def worker(session):
        nonlocal done, received
        while time.perf_counter() < stop_at:
            async with session.get(f"{base}/chunks/{rng.choice(ids)}") as reply:
                body = await reply.read()
                if reply.status != 200:
                    raise SystemExit(f"{base} answered a chunk GET with {reply.status}")
                received += len(body)
                done += 1

    connector = aiohttp.TCPConnector(limit=GET_CONCURRENCY)
    async with aiohttp.ClientSession(connector=connector) as session:
        start = time.perf_counter()
        await asyncio.gather(*(worker(session) for _ in range(GET_CONCURRENCY)))
        elapsed = time.perf_counter() - start
    return done / elapsed, received / elapsed


def chunk_gets(folder: Path, worlds: Path, rounds: int) -> dict[str, float]:
    """Both servers up side by side; rounds alternate between them; medians."""
    process, url = start_server(folder, worlds)
    nginx = None
    try:
        with urllib.request.urlopen(f"{url}/worlds/map12") as reply:
            manifest = scene.decode_manifest(reply.read())
        chunks = folder / "chunks"
        chunks.mkdir()
        for ref in manifest.chunks:
            with urllib.request.urlopen(f"{url}/chunks/{ref.id}") as reply:
                (chunks / ref.id).write_bytes(reply.read())
        ids = [ref.id for ref in manifest.chunks]
        port = free_port()
        conf = folder / "nginx.conf"
        conf.write_text(NGINX_CONF.format(folder=folder, port=port, chunks=chunks))
        nginx = subprocess.Popen([shutil.which("nginx") or "/usr/sbin/nginx", "-c", str(conf)])
        peer = f"http://127.0.0.1:{port}"
        wait_until_up(f"{peer}/chunks/{ids[0]}", nginx)
        ours, theirs = [], []
        for _ in range(rounds):
            ours.append(asyncio.run(hammer(url, ids, GET_SECONDS)))
            theirs.append(asyncio.run(hammer(peer, ids, GET_SECONDS)))
    finally:
        stop(process)
        if nginx is not None:
            stop(nginx)
    (ours_rate, ours_bytes), (nginx_rate, nginx_bytes) = (sorted(r)[len(r) // 2] for r in
                                                          (ours, theirs))  # fmt: skip
    print(
        f"chunk GETs, {GET_CONCURRENCY} connections, medians of {rounds} x {GET_SECONDS:.0f} s: "
        f"ours {ours_rate:.0f} req/s ({ours_bytes / 1e6:.1f} MB/s), "
        f"nginx {nginx_rate:.0f} req/s ({nginx_bytes / 1e6:.1f} MB/s)"
    )
    return {"ours": ours_rate, "nginx": nginx_rate}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--throttle", type=float, default=1_000_000.0, help="link bytes/s")
    parser.add_argument("--clients", type=int, default=1000)
    parser.add_argument("--edits", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3, help="repetitions for the medians")
    args = parser.parse_args()
    _, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (hard, hard))
    with tempfile.TemporaryDirectory(prefix="cuvr-bench-") as name:
        folder = Path(name)
        folder.chmod(0o755)  # nginx workers run as www-data
        doom = import_map12(folder)
        view = first_view(folder, doom, args.throttle, args.rounds)
        process, url = start_server(folder, fan_out_world(folder))
        try:
            fan = asyncio.run(fan_out(url, args.clients, args.edits, process.pid))
        finally:
            stop(process)
        gets = chunk_gets(folder, doom, args.rounds)
    ratio = view["view"] / view["plain"]
    print(
        f"summary: first complete view progressive/plain {ratio:.3f} (target <= 0.2: "
        f"{'met' if ratio <= 0.2 else 'NOT met'}; the client's frame then "
        f"{view['pixels_off']} pixels off the whole world's), against the plain bytes alone "
        f"{view['view'] / view['plain_bytes']:.3f}, against the usdc alone "
        f"{view['view'] / view['usdc']:.3f}, progressive/floor "
        f"{view['view'] / view['view_floor']:.2f} "
        f"({view['view'] / view['view_floor_manifest']:.2f} with the manifest); panorama "
        f"{view['panorama'] / view['plain']:.3f} of plain, "
        f"{view['panorama'] / view['panorama_floor']:.2f} of its floor "
        f"({view['panorama'] / view['panorama_floor_manifest']:.2f} with the manifest); "
        f"{args.clients} streams fan-out p50 {fan['p50']:.1f} ms p99 {fan['p99']:.1f} ms, "
        f"{fan['per_client'] / 1024:.0f} KiB/client; chunk GETs ours/nginx "
        f"{gets['ours'] / gets['nginx']:.2f}"
    )


if __name__ == "__main__":
    main()
