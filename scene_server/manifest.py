"""A world's manifest (`protocol.scene.Manifest`): what a client needs before its first chunk.

Version; per room its bounding box, the rooms its portals open into, the channel in force (the
allocation, which may differ from what the world file requested), its geometry and exhibit
chunks and the textures it shows; per texture its mip level chunks; spawn points; every chunk
with id, size and kind; the update group; the server's public key; the federation links (LINK
walls and the URLs they lead to).
"""

from __future__ import annotations

import asyncio
import gzip
from dataclasses import dataclass

import numpy as np

from protocol import scene
from scene_server.allocation import Allocator
from scene_server.hosting import HostedWorld, WorldState
from worlds.chunks import Chunk
from worlds.model import NO_INDEX, Channel, ThingKind, WallFlag, World


@dataclass(frozen=True)
class ChannelsInForce:
    """The allocations one version of a world has, by room, and its update group's: read from
    the allocator on the event loop, which changes it, so the manifest can be built off it."""

    rooms: tuple[Channel, ...]
    update: Channel


def channels_in_force(world_id: str, world: World, allocator: Allocator) -> ChannelsInForce:
    rooms = tuple(allocator.room_channel(world_id, world, r) for r in range(len(world.rooms)))
    return ChannelsInForce(rooms, allocator.update_channel(world_id))


def manifest(
    world_id: str, state: WorldState, channels: ChannelsInForce, server_key: str
) -> scene.Manifest:
    """The manifest of `state`: a pure function of its arguments, so any thread may build it."""
    world, packed = state.world, state.packed
    index = {chunk_id: i for i, chunk_id in enumerate(packed.chunks)}
    return scene.Manifest(
        world=world_id,
        version=state.version,
        rooms=tuple(_room(state, channels.rooms[r], r, index) for r in range(len(world.rooms))),
        spawns=_spawns(state),
        chunks=tuple(chunk_ref(world, c) for c in packed.chunks.values()),
        server_key=server_key,
        update_group=scene.ChannelRef(channels.update.group, channels.update.port),
        links=federation_links(world),
        textures=tuple(
            scene.TextureEntry(texture.name, tuple(index[c] for c in levels))
            for texture, levels in zip(world.textures, packed.texture_levels, strict=True)
        ),
    )


async def encoded_manifest(
    hosted: HostedWorld, allocator: Allocator, server_key: str, coding: str
) -> bytes:
    """The manifest's bytes in `coding` ("identity" or "gzip"), made once per version: a
    thousand clients joining must not each cost the server a big world's build, encode and
    gzip.

    Only the channels in force are read here, on the event loop, because the loop changes
    the allocator; building the message (35 ms for MAP12), encoding and gzip run in a thread,
    shared by every request that comes meanwhile and shielded from their going away.
    """
    state = hosted.state
    cache = state.manifests
    if "identity" not in cache:
        channels = channels_in_force(hosted.id, state.world, allocator)
        build = asyncio.to_thread(_encoded, hosted.id, state, channels, server_key)
        cache["identity"] = asyncio.ensure_future(build)
    if coding == "gzip" and "gzip" not in cache:
        cache["gzip"] = asyncio.ensure_future(_gzipped(cache["identity"]))
    return await asyncio.shield(cache[coding])


def _encoded(world_id: str, state: WorldState, channels: ChannelsInForce, key: str) -> bytes:
    return scene.encode_manifest(manifest(world_id, state, channels, key))


async def _gzipped(identity: asyncio.Future[bytes]) -> bytes:
    body = await identity
    return await asyncio.to_thread(gzip.compress, body, compresslevel=6, mtime=0)


def chunk_ref(world: World, chunk: Chunk) -> scene.ChunkRef:
    if chunk.texture != NO_INDEX:
        name = world.textures[chunk.texture].name
    elif chunk.room != NO_INDEX:
        name = world.room_names[chunk.room]
    else:
        name = world.name
    kind = scene.ChunkKind.from_json(chunk.kind)
    return scene.ChunkRef(chunk.id, chunk.size, kind, name, max(chunk.level, 0))


def _room(state: WorldState, channel: Channel, room: int, index: dict[str, int]) -> scene.RoomEntry:
    world, compiled, packed = state.world, state.compiled, state.packed
    neighbours, _ = compiled.neighbours(room)
    chunks = dict.fromkeys(index[c] for c in (packed.rooms[room], *packed.exhibits[room]))
    bounds = compiled.room_bounds[room]
    bbox = tuple(float(v) for v in bounds) if np.isfinite(bounds).all() else (0.0,) * 4
    return scene.RoomEntry(
        world.room_names[room],
        bbox,
        tuple(sorted(set(neighbours.tolist()))),
        scene.ChannelRef(channel.group, channel.port),
        tuple(chunks),
        packed.room_textures[room],
    )


def _spawns(state: WorldState) -> tuple[scene.SpawnPoint, ...]:
    world, compiled = state.world, state.compiled
    spawns = []
    for thing in world.things[world.things["kind"] == ThingKind.SPAWN]:
        x, y = float(thing["x"]), float(thing["y"])
        room = compiled.room_at(x, y)
        if room != NO_INDEX:  # a spawn outside every room is a validator warning, not ours
            spawns.append(scene.SpawnPoint(x, y, float(thing["z"]), float(thing["angle"]), room))
    return tuple(spawns)


def federation_links(world: World) -> tuple[scene.FederationLink, ...]:
    """LINK walls: the room on this side and the URL of the room on another server."""
    walls = world.walls
    linked = np.flatnonzero(((walls["flags"] & WallFlag.LINK) != 0) & (walls["link"] != NO_INDEX))
    return tuple(
        scene.FederationLink(int(w), int(walls["front"][w]), world.links[walls["link"][w]])
        for w in linked
    )
