"""The JSON body of `POST /worlds/{id}/edits`: a batch of `protocol.scene` edit operations.

    {"ops": [{"op": "MoveWall", "wall": 3, "x0": 0.0, "y0": 0.0, "x1": 2.0, "y1": 0.0}, ...]}

Each object names an op class and gives exactly its fields; the op's own checks apply.
(The signed update the server broadcasts uses scene's canonical binary encoding instead.)
"""

from __future__ import annotations

import dataclasses
import json

from protocol.errors import ProtocolError, check_size
from protocol.scene import MAX_OPS, OPS, Op

MAX_BATCH_BYTES = 256 * 1024
OP_CLASSES: dict[str, type[Op]] = {cls.__name__: cls for cls in OPS.values()}


def encode_batch(ops: list[Op] | tuple[Op, ...]) -> bytes:
    items = [{"op": type(op).__name__, **dataclasses.asdict(op)} for op in ops]
    return json.dumps({"ops": items}, separators=(",", ":"), allow_nan=False).encode()


def decode_batch(data: bytes) -> tuple[Op, ...]:
    where = "edits"
    check_size(where, data, 2, MAX_BATCH_BYTES)
    try:
        batch = json.loads(data)
    except (ValueError, RecursionError) as error:
        raise ProtocolError(where, f"body is not JSON ({str(error)[:120]})") from None
    if not isinstance(batch, dict) or set(batch) != {"ops"} or not isinstance(batch["ops"], list):
        raise ProtocolError(where, 'expected {"ops": [operation, ...]}')
    if not 1 <= len(batch["ops"]) <= MAX_OPS:
        raise ProtocolError(where, f"{len(batch['ops'])} operations, expected 1..{MAX_OPS}")
    return tuple(_op(i, item) for i, item in enumerate(batch["ops"]))


def _op(index: int, item: object) -> Op:
    where = f"edits.ops[{index}]"
    if not isinstance(item, dict) or not isinstance(item.get("op"), str):
        raise ProtocolError(where, 'expected an object with "op" naming the operation')
    cls = OP_CLASSES.get(item["op"])
    if cls is None:
        raise ProtocolError(where, f"unknown op {item['op'][:40]!r}; known: {sorted(OP_CLASSES)}")
    fields = {f.name for f in dataclasses.fields(cls)}
    given = set(item) - {"op"}
    if given != fields:
        missing, extra = sorted(fields - given), sorted(given - fields)[:5]
        raise ProtocolError(where, f"{cls.__name__}: missing {missing}, unknown {extra}")
    try:
        return cls(**{k: v for k, v in item.items() if k != "op"})
    except (TypeError, ValueError) as error:  # ProtocolError is a ValueError
        raise ProtocolError(where, str(error)[:200]) from None
