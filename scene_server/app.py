"""The HTTP and WebSocket app: an aiohttp app factory over a `SceneServer`, with thin handlers.

Hostile input gets a clear 4xx and never takes the server down: bodies are size-limited,
chunk ids must be 64 hex digits, JSON that does not parse is a 400, a batch that breaks the world
is a 422 with the validator's findings, a world upload that is not a self-contained USD file is a
400 (it is parsed in a child process, see `scene_server.upload`).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import re
import time
from collections import Counter
from collections.abc import Awaitable, Callable

from aiohttp import web

from protocol import scene
from protocol.errors import ProtocolError
from scene_server.config import Limits
from scene_server.edits import EditError
from scene_server.hosting import HostedWorld
from scene_server.manifest import encoded_manifest, federation_links
from scene_server.server import EditRejected, SceneServer
from scene_server.stream import RateBucket, StreamSession, Throttle
from scene_server.telemetry import log

SERVER_KEY = web.AppKey("server", SceneServer)
SAP_TASK = web.AppKey("sap", asyncio.Task)
CHUNK_ID = re.compile(r"[0-9a-f]{64}")
DECIMAL = re.compile(r"[0-9]+")
ROOM_DIGITS, SEQ_DIGITS = 10, 19  # enough for any room index, and for 2^63 - 1
EDITING_ROLES = ("editor", "owner")
MAX_TRACKED_PEERS = 10_000
PACING_PIECE = 64 * 1024  # bytes per throttled write of a paced body
REJECTION_STATUS = {400: web.HTTPBadRequest, 409: web.HTTPConflict,
                    422: web.HTTPUnprocessableEntity}  # fmt: skip
Handler = Callable[[web.Request], Awaitable[web.StreamResponse]]


def create_app(server: SceneServer) -> web.Application:
    limits = server.config.limits
    app = web.Application(
        client_max_size=limits.max_body_bytes,
        middlewares=[_errors, _Admission(limits)],
    )
    app[SERVER_KEY] = server
    app.on_startup.append(_start_announcing)
    app.on_shutdown.append(_close_streams)
    app.on_cleanup.append(_stop_server)
    app.add_routes(
        [
            web.get("/healthz", healthz),
            web.get("/metrics", metrics),
            web.get("/worlds", list_worlds),
            web.get("/worlds/{world}", get_manifest),
            web.put("/worlds/{world}", put_world),
            web.get("/worlds/{world}/world.usdc", download_world),
            web.get("/worlds/{world}/links", links),
            web.get("/worlds/{world}/rooms/{room}.sdp", room_description),
            web.get("/worlds/{world}/updates", updates_since),
            web.post("/worlds/{world}/edits", post_edits),
            web.get("/worlds/{world}/stream", stream),
            web.get("/chunks/{chunk}", get_chunk),
        ]
    )
    return app


async def _start_announcing(app: web.Application) -> None:
    server = app[SERVER_KEY]
    if server.config.sap:
        app[SAP_TASK] = asyncio.create_task(server.announce_rooms())


async def _close_streams(app: web.Application) -> None:
    if SAP_TASK in app:
        app[SAP_TASK].cancel()
        await asyncio.gather(app[SAP_TASK], return_exceptions=True)
    for ws in list(app[SERVER_KEY].sockets):
        await ws.close(code=1001, message=b"server shutting down")


async def _stop_server(app: web.Application) -> None:
    server = app[SERVER_KEY]
    await server.drain()
    server.close()


def _problem(status: type[web.HTTPException], message: str, **extra: object) -> web.HTTPException:
    body = json.dumps({"error": message, **extra})
    return status(text=body, content_type="application/json")


@web.middleware
async def _errors(request: web.Request, handler: Handler) -> web.StreamResponse:
    try:
        return await handler(request)
    except web.HTTPException as error:
        if error.status >= 400:
            request.app[SERVER_KEY].metrics.reject(str(error.status))
        raise
    except ConnectionResetError:  # the client went away mid-request: nothing of ours failed
        log("client went away", path=request.path, peer=request.remote)
        raise _problem(web.HTTPBadRequest, "the request was cut short") from None
    except Exception as error:
        # The client gets one line; the operator's log keeps the traceback to fix it by.
        log("request failed", path=request.path, error=repr(error), level=40, exc_info=True)
        raise _problem(web.HTTPInternalServerError, "internal error; see the server log") from None


class _Admission:
    """The connection limits (requests in progress, open streams included: in all, and from
    one client address) and per-client-address token buckets."""

    def __init__(self, limits: Limits) -> None:
        self.limits = limits
        self.active = 0
        self._active_from: Counter[str] = Counter()
        self._buckets: dict[str, RateBucket] = {}
        self.__middleware_version__ = 1

    async def __call__(self, request: web.Request, handler: Handler) -> web.StreamResponse:
        peer = request.remote or "?"
        if self.active >= self.limits.max_connections:
            raise _problem(web.HTTPServiceUnavailable, "connection limit reached; retry later")
        if self._active_from[peer] >= self.limits.max_connections_per_peer:
            raise _problem(web.HTTPTooManyRequests, "too many connections from your address; "
                           "close some streams first")  # fmt: skip
        if not self._bucket(peer).take():
            raise _problem(web.HTTPTooManyRequests, "rate limit exceeded; slow down")
        self.active += 1
        self._active_from[peer] += 1
        try:
            return await handler(request)
        finally:
            self.active -= 1
            self._active_from[peer] -= 1
            if not self._active_from[peer]:
                del self._active_from[peer]

    def _bucket(self, peer: str) -> RateBucket:
        if len(self._buckets) > MAX_TRACKED_PEERS:
            # A bucket that has refilled is the same as no bucket: forget those.
            now = time.monotonic()
            self._buckets = {p: b for p, b in self._buckets.items() if not b.refilled(now)}
        if peer not in self._buckets:
            self._buckets[peer] = _rate_bucket(self.limits)
        return self._buckets[peer]


def _rate_bucket(limits: Limits) -> RateBucket:
    return RateBucket(limits.requests_per_second, limits.request_burst)


def _hosted(request: web.Request) -> HostedWorld:
    hosted = request.app[SERVER_KEY].worlds.get(request.match_info["world"])
    if hosted is None:
        raise _problem(web.HTTPNotFound, f"no world {request.match_info['world']!r} here")
    return hosted


async def _manifest(request: web.Request, hosted: HostedWorld, coding: str = "identity") -> bytes:
    """The manifest's encoded bytes, made once per version (encoded_manifest's cache)."""
    server = request.app[SERVER_KEY]
    return await encoded_manifest(hosted, server.allocator, server.public_key_hex, coding)


async def healthz(request: web.Request) -> web.Response:
    return web.Response(text="ok\n")


async def metrics(request: web.Request) -> web.Response:
    text = request.app[SERVER_KEY].metrics.render()
    return web.Response(text=text, content_type="text/plain", charset="utf-8")


async def list_worlds(request: web.Request) -> web.Response:
    server = request.app[SERVER_KEY]
    worlds = [
        {"id": h.id, "name": h.state.world.name, "version": h.state.version,
         "manifest": f"/worlds/{h.id}", "rooms": len(h.state.world.rooms)}
        for h in server.worlds.values()
    ]  # fmt: skip
    return web.json_response({"worlds": worlds})


async def get_manifest(request: web.Request) -> web.StreamResponse:
    hosted = _hosted(request)
    # Nothing streams before the manifest has arrived, so on a slow link every byte of it
    # delays the first view: send it gzipped (about a quarter the size) to whoever takes that.
    coding = "gzip" if _accepts_gzip(request) else "identity"
    body = await _manifest(request, hosted, coding)
    headers = {"Content-Type": "application/json", "Vary": "Accept-Encoding"}
    if coding == "gzip":
        headers["Content-Encoding"] = "gzip"
    return await _send_paced(request, body, headers)


def _accepts_gzip(request: web.Request) -> bool:
    for offer in request.headers.get("Accept-Encoding", "").split(","):
        coding, _, parameters = offer.partition(";")
        if coding.strip().lower() == "gzip":
            quality = parameters.replace(" ", "").lower().removeprefix("q=") or "1"
            try:
                return float(quality) > 0  # "gzip;q=0" refuses it
            except ValueError:
                return False
    return False


async def links(request: web.Request) -> web.Response:
    """Federation: this world's LINK walls and the URLs of the rooms they lead to."""
    found = federation_links(_hosted(request).state.world)
    return web.json_response({"links": [dataclasses.asdict(link) for link in found]})


async def get_chunk(request: web.Request) -> web.Response:
    chunk_id = request.match_info["chunk"]
    if not CHUNK_ID.fullmatch(chunk_id):
        raise _problem(web.HTTPBadRequest, "a chunk id is 64 lower-case hex digits (SHA-256)")
    server = request.app[SERVER_KEY]
    chunk = server.chunk(chunk_id)
    if chunk is None:
        raise _problem(web.HTTPNotFound, f"no chunk {chunk_id}")
    headers = {"ETag": f'"{chunk_id}"', "Cache-Control": "public, max-age=31536000, immutable"}
    if request.headers.get("If-None-Match", "") in (f'"{chunk_id}"', chunk_id, "*"):
        return web.Response(status=304, headers=headers)
    await Throttle(server.config.throttle_bytes_per_second).spend(chunk.size)
    server.metrics.chunks_served += 1
    server.metrics.bytes_sent += chunk.size
    return web.Response(body=chunk.data, headers=headers, content_type="application/octet-stream")


async def download_world(request: web.Request) -> web.StreamResponse:
    server, hosted = request.app[SERVER_KEY], _hosted(request)
    data = await server.usdc(hosted)
    return await _send_paced(request, data, {"Content-Type": "application/octet-stream"})


async def _send_paced(
    request: web.Request, data: bytes, headers: dict[str, str]
) -> web.StreamResponse:
    """A body sent in pieces at the server's throttle (unlimited unless configured)."""
    server = request.app[SERVER_KEY]
    response = web.StreamResponse(headers={**headers, "Content-Length": str(len(data))})
    await response.prepare(request)
    throttle = Throttle(server.config.throttle_bytes_per_second)
    for start in range(0, len(data), PACING_PIECE):
        piece = data[start : start + PACING_PIECE]
        await throttle.spend(len(piece))
        await response.write(piece)
    server.metrics.bytes_sent += len(data)
    await response.write_eof()
    return response


async def room_description(request: web.Request) -> web.Response:
    server, hosted = request.app[SERVER_KEY], _hosted(request)
    text = request.match_info["room"]
    room = _decimal(text, ROOM_DIGITS)
    if room is None or room >= len(hosted.state.world.rooms):
        raise _problem(web.HTTPNotFound, f"no room {text!r}")
    return web.Response(body=server.room_sdp(hosted, room), content_type="application/sdp")


def _decimal(text: str, most_digits: int) -> int | None:
    """`text` as a whole number if it is at most `most_digits` ASCII digits: int() also takes
    "٣" and " 1", and refuses (ValueError) more than 4,300 digits, which a URL can hold."""
    return int(text) if len(text) <= most_digits and DECIMAL.fullmatch(text) else None


async def updates_since(request: web.Request) -> web.Response:
    server, hosted = request.app[SERVER_KEY], _hosted(request)
    since = _decimal(request.query.get("since", "0"), SEQ_DIGITS)
    if since is None or since >= 2**63:  # the journal's sequence numbers are SQLite integers
        raise _problem(web.HTTPBadRequest, "since must be a sequence number, 0 to 2^63 - 1")
    if hosted.state.version - since > server.config.limits.max_repair_gap:
        body = b'{"manifest":' + await _manifest(request, hosted) + b',"resync":true}'
        return web.Response(body=body, content_type="application/json")
    entries = server.updates_since(hosted.id, since)
    return web.json_response(
        {"version": hosted.state.version, "updates": [e.update.hex() for e in entries]}
    )


def _role(request: web.Request, world_id: str) -> str:
    header = request.headers.get("Authorization", "")
    if not header.startswith("Bearer "):
        raise _problem(web.HTTPUnauthorized, "edits need an Authorization: Bearer token")
    role = request.app[SERVER_KEY].config.role(header.removeprefix("Bearer ").strip(), world_id)
    if role is None:
        raise _problem(web.HTTPUnauthorized, "unknown bearer token")
    return role


def _rejection(rejected: EditRejected) -> web.HTTPException:
    status = REJECTION_STATUS[rejected.status]
    return _problem(status, rejected.reason, findings=list(rejected.findings))


async def _read_limited(request: web.Request, limit: int) -> bytes:
    """The body, refusing (413) one over `limit` bytes before reading it all."""
    if (request.content_length or 0) > limit:
        raise _too_large(limit, request.content_length or 0)
    body = bytearray()
    async for piece in request.content.iter_chunked(64 * 1024):
        body += piece
        if len(body) > limit:
            raise _too_large(limit, len(body))
    return bytes(body)


def _too_large(limit: int, size: int) -> web.HTTPException:
    body = json.dumps({"error": f"the body is over the limit of {limit} bytes"})
    return web.HTTPRequestEntityTooLarge(
        max_size=limit, actual_size=size, text=body, content_type="application/json"
    )


async def put_world(request: web.Request) -> web.Response:
    """Owners upload a new world as one self-contained USD file (the form /world.usdc has)."""
    server = request.app[SERVER_KEY]
    try:
        world_id = scene.check_world_id(request.match_info["world"])
    except ProtocolError as error:
        raise _problem(web.HTTPBadRequest, str(error)) from None
    if "." in world_id:  # a world's id is its file name up to the first dot
        raise _problem(web.HTTPBadRequest, f"an uploaded world's id has no dots: {world_id!r}")
    if _role(request, world_id) != "owner":
        raise _problem(web.HTTPForbidden, "only owners may upload worlds")
    data = await _read_limited(request, server.config.limits.max_upload_bytes)
    try:
        hosted = await server.add_world(world_id, data)
    except EditRejected as rejected:
        raise _rejection(rejected) from None
    body = await _manifest(request, hosted)
    return web.Response(body=body, status=201, content_type="application/json")


async def post_edits(request: web.Request) -> web.Response:
    server, hosted = request.app[SERVER_KEY], _hosted(request)
    role = _role(request, hosted.id)
    if role not in EDITING_ROLES:
        raise _problem(web.HTTPForbidden, f"role {role!r} may not edit; editors and owners may")
    body = await request.read()
    try:
        seq = await server.accept_edit(hosted, body)
    except EditRejected as rejected:
        raise _rejection(rejected) from None
    except EditError as error:
        raise _problem(web.HTTPUnprocessableEntity, str(error)) from None
    return web.json_response({"seq": seq, "version": seq})


async def stream(request: web.Request) -> web.WebSocketResponse:
    server, hosted = request.app[SERVER_KEY], _hosted(request)
    # A Hello lists every chunk the client holds, which for a big world is megabytes.
    ws = web.WebSocketResponse(max_msg_size=scene.MAX_FRAME_JSON_BYTES, heartbeat=30)
    await ws.prepare(request)
    server.metrics.clients += 1
    server.sockets.add(ws)
    try:
        rate, limits = server.config.throttle_bytes_per_second, server.config.limits
        session = StreamSession(ws, hosted, server.metrics, rate, _rate_bucket(limits),
                                limits.first_frame_seconds)  # fmt: skip
        await session.run()
    except ConnectionResetError:
        pass
    finally:
        server.metrics.clients -= 1
        server.sockets.discard(ws)
        await ws.close()
    return ws
