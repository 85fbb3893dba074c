"""Scene wire types: manifest, stream frames, signed updates and their multicast fragments."""

from __future__ import annotations

import hashlib
import json
import random
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from hypothesis import given
from hypothesis import strategies as st

from protocol import edit_batch, scene
from protocol.errors import ProtocolError

VECTORS = json.loads((Path(scene.__file__).parent / "vectors" / "scene_update.json").read_text())
KEY = Ed25519PrivateKey.from_private_bytes(bytes.fromhex(VECTORS["private_key"]))
PUBLIC = KEY.public_key()

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
names = st.text(st.characters(min_codepoint=32, max_codepoint=0x7FF), max_size=40).filter(
    str.isprintable
)
groups = st.tuples(st.integers(0, 255), st.integers(0, 255)).map(lambda p: f"239.255.{p[0]}.{p[1]}")
even_ports = st.integers(512, 32765).map(lambda half: half * 2)
world_ids = st.from_regex(r"[a-z0-9][a-z0-9._-]{0,20}", fullmatch=True)
chunk_ids = st.binary(min_size=1, max_size=64).map(lambda b: hashlib.sha256(b).hexdigest())

FIELD_STRATEGIES = {
    "I": st.integers(0, 2**32 - 1), "i": st.integers(-1, 2**31 - 1), "H": st.integers(0, 65535),
    "B": st.integers(0, 1), "d": finite, "s": names, "g": groups,
}  # fmt: skip


def op_strategy(cls: type[scene.Op]) -> st.SearchStrategy[scene.Op]:
    fields = [FIELD_STRATEGIES[spec] for spec in cls.layout]
    if cls is scene.SetChannel:
        fields[-1] = even_ports
    return st.tuples(*fields).map(lambda values: cls(*values))


ops = st.one_of([op_strategy(cls) for cls in scene.OPS.values()])
updates = st.builds(
    scene.SceneUpdate, world_ids, st.integers(0, 2**64 - 1), st.integers(0, 2**64 - 1),
    st.lists(ops, max_size=20).map(tuple),
)  # fmt: skip


# --- vectors -----------------------------------------------------------------------------


def vector_update() -> scene.SceneUpdate:
    spec = VECTORS["update"]
    built = tuple(
        getattr(scene, op["op"])(**{k: v for k, v in op.items() if k != "op"}) for op in spec["ops"]
    )
    return scene.SceneUpdate(spec["world"], spec["seq"], spec["version"], built)


def test_update_vector_both_ways() -> None:
    signed = bytes.fromhex(VECTORS["signed_hex"])
    assert scene.public_key_hex(PUBLIC) == VECTORS["public_key"]
    assert scene.canonical_update_bytes(vector_update()).hex() == VECTORS["body_hex"]
    assert scene.encode_update(vector_update(), KEY) == signed  # Ed25519 is deterministic
    assert scene.decode_update(signed, PUBLIC) == vector_update()
    assert scene.fragment_update(signed, 1) == [bytes.fromhex(VECTORS["fragment_hex"])]
    assert scene.UpdateReassembler().add(bytes.fromhex(VECTORS["fragment_hex"])) == signed


# --- chunk ids and manifest --------------------------------------------------------------


@pytest.mark.parametrize(
    "bad",
    ["../../etc/passwd", "A" * 64, "0" * 63, "0" * 65, "0" * 63 + "\n", "0" * 62 + "/x", 12, None],
)
def test_chunk_ids_are_exactly_64_lowercase_hex(bad: object) -> None:
    with pytest.raises(ProtocolError):
        scene.check_chunk_id(bad)


def test_chunk_id_is_sha256_hex() -> None:
    assert scene.chunk_id(b"abc") == (
        "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"  # FIPS 180-2 example
    )


@st.composite
def manifests(draw: st.DrawFn) -> scene.Manifest:
    payloads = draw(st.lists(st.binary(max_size=40), unique=True, max_size=6))
    chunks = tuple(
        scene.ChunkRef(scene.chunk_id(p), len(p), draw(st.sampled_from(scene.ChunkKind)),
                       draw(names), draw(st.integers(0, 15)))
        for p in payloads
    )  # fmt: skip
    mips = [i for i, c in enumerate(chunks) if c.kind == scene.ChunkKind.TEXTURE_MIP]
    textures = tuple(
        scene.TextureEntry(draw(names), tuple(draw(st.lists(st.sampled_from(mips), max_size=3))))
        for _ in range(draw(st.integers(0, 3) if mips else st.just(0)))
    )
    count = draw(st.integers(1, 4))
    rooms = []
    for _ in range(count):
        x, y = draw(finite), draw(finite)
        bbox = (min(x, y), min(x, y), max(x, y), max(x, y))
        portals = tuple(draw(st.lists(st.integers(0, count - 1), max_size=3)))
        mine = tuple(draw(st.lists(st.integers(0, len(chunks) - 1), max_size=3))) if chunks else ()
        seen = (
            tuple(draw(st.lists(st.integers(0, len(textures) - 1), max_size=3))) if textures else ()
        )
        channel = scene.ChannelRef(draw(groups), draw(even_ports))
        rooms.append(scene.RoomEntry(draw(names), bbox, portals, channel, mine, seen))
    spawns = tuple(
        scene.SpawnPoint(
            draw(finite), draw(finite), draw(finite), draw(finite), draw(st.integers(0, count - 1))
        )
        for _ in range(draw(st.integers(0, 3)))
    )
    links = tuple(
        scene.FederationLink(draw(st.integers(0, 2**31 - 1)), draw(st.integers(0, count - 1)),
                             "https://" + draw(names).replace(" ", "-"))
        for _ in range(draw(st.integers(0, 2)))
    )  # fmt: skip
    return scene.Manifest(
        draw(world_ids), draw(st.integers(0, 2**63 - 1)), tuple(rooms), spawns, chunks,
        scene.public_key_hex(PUBLIC), scene.ChannelRef(draw(groups), draw(even_ports)), links,
        textures,
    )  # fmt: skip


@given(manifests())
def test_manifest_round_trips(manifest: scene.Manifest) -> None:
    assert scene.decode_manifest(scene.encode_manifest(manifest)) == manifest


def sample_manifest() -> scene.Manifest:
    room_data, mips = b"room bytes", (b"2x2 texels", b"1x1")
    geometry = scene.ChunkRef(scene.chunk_id(room_data), len(room_data), scene.ChunkKind.ROOM,
                              "hall")  # fmt: skip
    levels = tuple(
        scene.ChunkRef(scene.chunk_id(m), len(m), scene.ChunkKind.TEXTURE_MIP, "brick", level)
        for level, m in enumerate(mips)
    )
    room = scene.RoomEntry(
        "hall", (0, 0, 4, 4), (0,), scene.ChannelRef("239.255.0.2", 5004), (0,), (0,)
    )
    spawn = scene.SpawnPoint(1, 1, 0, 0, 0)
    update_group = scene.ChannelRef("239.255.0.1", 5000)
    link = scene.FederationLink(3, 0, "https://far.example/worlds/lobby#hall")
    return scene.Manifest(
        "demo", 1, (room,), (spawn,), (geometry, *levels), VECTORS["public_key"], update_group,
        (link,), (scene.TextureEntry("brick", (2, 1)),),
    )  # fmt: skip


def sample_manifest_json() -> dict:
    return json.loads(scene.encode_manifest(sample_manifest()))


def test_a_room_names_its_chunks_and_its_textures_levels_by_index() -> None:
    manifest = sample_manifest()
    geometry, fine, coarse = manifest.chunks
    assert manifest.room_geometry(0) == geometry
    assert manifest.room_chunks(0) == (geometry, coarse, fine)
    assert sample_manifest_json()["rooms"][0]["chunks"] == [0]


@pytest.mark.parametrize(
    ("change", "where"),
    [
        (lambda m: m.update(extra=1), "unknown keys"),
        (lambda m: m.pop("spawns"), "missing keys"),
        (lambda m: m.update(format=1), "format"),
        (lambda m: m.update(world="../up"), "world"),
        (lambda m: m.update(version=True), "version"),
        (lambda m: m["rooms"][0].update(portals=[5]), "portals"),
        (lambda m: m["rooms"][0].update(chunks=[3]), "rooms\\[0\\].chunks"),
        (lambda m: m["rooms"][0].update(chunks=["f" * 64]), "rooms\\[0\\].chunks"),
        (lambda m: m["rooms"][0].update(textures=[1]), "rooms\\[0\\].textures"),
        (lambda m: m["rooms"][0].update(chunks=[True]), "rooms\\[0\\].chunks"),
        (lambda m: m["rooms"][0].pop("textures"), "missing keys"),
        (lambda m: m["textures"][0].update(levels=[0]), "no mip level"),
        (lambda m: m["textures"][0].update(levels=[7]), "textures\\[0\\].levels"),
        (lambda m: m["textures"][0].update(levels=[1] * 17), "at most 16"),
        (lambda m: m["textures"][0].update(name=5), "texture"),
        (lambda m: m["textures"][0].update(extra=1), "unknown keys"),
        (lambda m: m.pop("textures"), "missing keys"),
        (lambda m: m["rooms"][0]["channel"].update(group="10.0.0.1"), "multicast"),
        (lambda m: m["rooms"][0]["channel"].update(port=5005), "odd"),
        (lambda m: m["chunks"][0].update(kind="script"), "kind"),
        (lambda m: m["chunks"][0].update(id=m["chunks"][0]["id"].upper()), "hex"),
        (lambda m: m["chunks"].append(m["chunks"][0]), "twice"),
        (lambda m: m.update(server_key="00" * 31), "server_key"),
        (lambda m: m["spawns"][0].update(room=1), "spawns"),
        (lambda m: m["rooms"][0].update(bbox=[4, 0, 0, 4]), "bbox"),
        (lambda m: m.pop("links"), "missing keys"),
        (lambda m: m["links"][0].update(room=1), "links.room"),
        (lambda m: m["links"][0].update(wall=-1), "link.wall"),
        (lambda m: m["links"][0].update(url="a\x00b"), "link.url"),
        (lambda m: m["links"][0].update(extra=1), "unknown keys"),
    ],
)
def test_manifest_decoding_is_strict(change, where: str) -> None:
    manifest = sample_manifest_json()
    change(manifest)
    with pytest.raises(ProtocolError, match=where):
        scene.decode_manifest(json.dumps(manifest).encode())


@pytest.mark.parametrize(
    "text",
    [b'{"x": NaN}', b"[1]", b"{" * 100_000, b'{"format": 1' + b"0" * 5000 + b"}", b"\xff\xfe{}"],
)
def test_hostile_json_is_refused(text: bytes) -> None:
    with pytest.raises(ProtocolError):
        scene.decode_manifest(text)


# --- stream frames -----------------------------------------------------------------------

text_frames = st.one_of(
    st.builds(scene.Hello, world_ids, st.lists(chunk_ids, max_size=5).map(tuple)),
    st.builds(
        scene.PoseUpdate,
        finite,
        finite,
        finite,
        finite,
        st.floats(0.01, 6.28),
        st.integers(-1, 1000),
    ),
    st.tuples(st.integers(0, 100), st.integers(0, 100)).map(
        lambda p: scene.Progress(min(p), max(p), min(p) * 10, max(p) * 10)
    ),
    st.builds(scene.Done, st.integers(0, 2**63 - 1)),
    st.builds(scene.Error, names),
)


@given(text_frames)
def test_text_frames_round_trip(message) -> None:
    text = scene.encode_text_frame(message)
    decode = (
        scene.decode_client_frame
        if isinstance(message, scene.Hello | scene.PoseUpdate)
        else scene.decode_server_frame
    )
    assert decode(text) == message


@given(st.binary(max_size=300), st.sampled_from(scene.ChunkKind), names, st.integers(0, 15))
def test_chunk_frames_round_trip(data: bytes, kind, name: str, level: int) -> None:
    chunk = scene.Chunk(scene.ChunkRef(scene.chunk_id(data), len(data), kind, name, level), data)
    assert scene.decode_server_frame(scene.encode_binary_frame(chunk)) == chunk


def test_chunk_frame_whose_bytes_do_not_hash_to_its_id_is_refused() -> None:
    data = b"texture"
    frame = scene.encode_binary_frame(
        scene.Chunk(scene.ChunkRef(scene.chunk_id(data), 7, scene.ChunkKind.TEXTURE_MIP), data)
    )
    with pytest.raises(ProtocolError, match="do not match"):
        scene.decode_server_frame(frame[:-1] + b"X")


def test_frames_in_the_wrong_direction_are_refused() -> None:
    with pytest.raises(ProtocolError, match="text frames only"):
        scene.decode_client_frame(b"\x01")
    with pytest.raises(ProtocolError, match="unexpected message type"):
        scene.decode_server_frame(scene.encode_text_frame(scene.Hello("demo")))
    with pytest.raises(ProtocolError, match="unexpected message type"):
        scene.decode_client_frame('{"type": ["hello"]}')


# --- signed updates ----------------------------------------------------------------------


@given(updates)
def test_updates_round_trip_and_encode_canonically(update: scene.SceneUpdate) -> None:
    signed = scene.encode_update(update, KEY)
    decoded = scene.decode_update(signed, PUBLIC)
    assert decoded == update
    assert scene.encode_update(decoded, KEY) == signed


@given(updates, st.data())
def test_any_changed_byte_breaks_the_signature(
    update: scene.SceneUpdate, data: st.DataObject
) -> None:
    signed = bytearray(scene.encode_update(update, KEY))
    position = data.draw(st.integers(0, len(signed) - 1))
    signed[position] ^= data.draw(st.integers(1, 255))
    with pytest.raises(scene.SignatureError):
        scene.decode_update(bytes(signed), PUBLIC)


def test_an_update_signed_by_another_key_is_refused() -> None:
    forged = scene.encode_update(vector_update(), Ed25519PrivateKey.generate())
    with pytest.raises(scene.SignatureError, match="does not verify"):
        scene.decode_update(forged, PUBLIC)
    assert issubclass(scene.SignatureError, ProtocolError)


def test_ops_refuse_values_that_have_no_canonical_form() -> None:
    with pytest.raises(ProtocolError):
        scene.MoveWall(0, float("nan"), 0, 0, 0)
    with pytest.raises(ProtocolError):
        scene.SetWallTextures(0, 2, "a", "b", "c")
    with pytest.raises(ProtocolError):
        scene.SetChannel(0, "10.1.1.1", 5004)
    with pytest.raises(ProtocolError):
        scene.SetFlatTextures(0, "x" * 256, "ceil")


# --- fragments ---------------------------------------------------------------------------


@given(updates, st.randoms(use_true_random=False))
def test_fragments_reassemble_in_any_order(
    update: scene.SceneUpdate, shuffle: random.Random
) -> None:
    signed = scene.encode_update(update, KEY)
    fragments = scene.fragment_update(signed, update.seq)
    assert all(len(f) <= 18 + scene.FRAGMENT_PAYLOAD for f in fragments)  # SPEC: 18-byte header
    shuffle.shuffle(fragments)
    reassembler = scene.UpdateReassembler()
    results = [reassembler.add(f) for f in fragments]
    assert results[:-1] == [None] * (len(fragments) - 1) and results[-1] == signed


def test_reassembler_holds_a_bounded_number_of_partial_updates() -> None:
    big = scene.SceneUpdate("demo", 0, 0, tuple(scene.DeleteWall(i) for i in range(1000)))
    signed = scene.encode_update(big, KEY)
    reassembler = scene.UpdateReassembler(max_pending=4)
    for seq in range(10):
        assert reassembler.add(scene.fragment_update(signed, seq)[0]) is None
    assert len(reassembler._pending) == 4
    fragments = scene.fragment_update(signed, 9)
    assert [reassembler.add(f) for f in fragments[1:]][-1] == signed


def test_fragment_counts_must_agree() -> None:
    signed = scene.encode_update(vector_update(), KEY)
    reassembler = scene.UpdateReassembler()
    first = scene.fragment_update(signed * 10, 5)[0]
    reassembler.add(first)
    with pytest.raises(ProtocolError, match="disagree"):
        reassembler.add(scene.fragment_update(signed, 5)[0])


# --- fuzz --------------------------------------------------------------------------------

BINARY_DECODERS = [
    scene.decode_manifest,
    scene.decode_server_frame,
    scene.decode_fragment,
    lambda data: scene.decode_update(data, PUBLIC),
    lambda data: scene.UpdateReassembler().add(data),
]


@given(data=st.binary(max_size=600))
def test_random_bytes_raise_only_protocol_error(data: bytes, only_protocol_error) -> None:
    for decode in BINARY_DECODERS:
        only_protocol_error(decode, data)
    only_protocol_error(scene.decode_client_frame, data.decode("latin-1"))
    only_protocol_error(scene.decode_server_frame, data.decode("latin-1"))


@given(update=updates, data=st.data())
def test_mutated_updates_signed_anew_raise_only_protocol_error(
    update, data, only_protocol_error, mutations
) -> None:
    """Re-signing mutated bodies gets past the signature, so the parser itself is fuzzed."""
    for body in mutations(scene.canonical_update_bytes(update), data):
        only_protocol_error(lambda b: scene.decode_update(b, PUBLIC), body + KEY.sign(body))


@given(manifest=manifests(), data=st.data())
def test_mutated_manifests_raise_only_protocol_error(
    manifest, data, only_protocol_error, mutations
) -> None:
    for candidate in mutations(scene.encode_manifest(manifest), data):
        only_protocol_error(scene.decode_manifest, candidate)


@given(message=text_frames, data=st.data())
def test_mutated_text_frames_raise_only_protocol_error(
    message, data, only_protocol_error, mutations
) -> None:
    for candidate in mutations(scene.encode_text_frame(message).encode(), data):
        text = candidate.decode("utf-8", "replace")
        only_protocol_error(scene.decode_client_frame, text)
        only_protocol_error(scene.decode_server_frame, text)


@given(payload=st.binary(max_size=200), data=st.data())
def test_mutated_chunk_frames_raise_only_protocol_error(
    payload, data, only_protocol_error, mutations
) -> None:
    ref = scene.ChunkRef(scene.chunk_id(payload), len(payload), scene.ChunkKind.EXHIBIT, "poster")
    for candidate in mutations(scene.encode_binary_frame(scene.Chunk(ref, payload)), data):
        only_protocol_error(scene.decode_server_frame, candidate)


# --- edit batches (the JSON body of POST /worlds/{id}/edits) -----------------------------


@given(st.lists(ops, min_size=1, max_size=20).map(tuple))
def test_edit_batches_round_trip(batch: tuple[scene.Op, ...]) -> None:
    assert edit_batch.decode_batch(edit_batch.encode_batch(batch)) == batch


@pytest.mark.parametrize(
    ("body", "where"),
    [
        (b'{"ops": []}', "0 operations"),
        (b'{"ops": [{"op": "DeleteWall", "wall": 1}], "x": 1}', 'expected {"ops"'),
        (b'{"ops": [{"op": "Explode", "wall": 1}]}', "unknown op"),
        (b'{"ops": [{"op": "DeleteWall"}]}', "missing"),
        (b'{"ops": [{"op": "DeleteWall", "wall": 1, "why": 2}]}', "unknown"),
        (b'{"ops": [{"op": "DeleteWall", "wall": -2}]}', "ops\\[0\\]"),
        (b'{"ops": [{"op": "MoveWall", "wall": 1, "x0": NaN, "y0": 0, "x1": 0, "y1": 0}]}',
         "ops\\[0\\]"),
        (b'{"ops": [{"op": "SetChannel", "room": 0, "group": "10.0.0.1", "port": 5000}]}',
         "multicast"),
        (b'{"ops": [7]}', "naming the operation"),
        (b"[" * 100_000, "not JSON"),
        (b"\xff\xfe", "not JSON"),
    ],
)  # fmt: skip
def test_edit_batch_decoding_is_strict(body: bytes, where: str) -> None:
    with pytest.raises(ProtocolError, match=where):
        edit_batch.decode_batch(body)


def test_edit_batches_are_bounded() -> None:
    too_many = edit_batch.encode_batch((scene.DeleteWall(1),) * (scene.MAX_OPS + 1))
    with pytest.raises(ProtocolError, match="operations"):
        edit_batch.decode_batch(too_many)
    with pytest.raises(ProtocolError, match="at most"):
        edit_batch.decode_batch(b" " * (edit_batch.MAX_BATCH_BYTES + 1))


@given(data=st.binary(max_size=600))
def test_random_edit_bodies_raise_only_protocol_error(data: bytes, only_protocol_error) -> None:
    only_protocol_error(edit_batch.decode_batch, data)


@given(batch=st.lists(ops, min_size=1, max_size=8), data=st.data())
def test_mutated_edit_batches_raise_only_protocol_error(
    batch, data, only_protocol_error, mutations
) -> None:
    for candidate in mutations(edit_batch.encode_batch(batch), data):
        only_protocol_error(edit_batch.decode_batch, candidate)
