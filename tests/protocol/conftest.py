"""Shared fuzz helpers (as fixtures: test modules cannot import each other under importlib mode).

A decoder may reject bytes only with ProtocolError."""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import pytest
from hypothesis import strategies as st

from protocol.errors import ProtocolError


def assert_only_protocol_error(decode: Callable[[bytes], object], data: bytes) -> None:
    with contextlib.suppress(ProtocolError):
        decode(data)


def mutate(raw: bytes, data: st.DataObject) -> list[bytes]:
    """A few random byte changes of a valid message, and a random truncation of them."""
    changed = bytearray(raw)
    if changed:
        for _ in range(data.draw(st.integers(1, 4))):
            changed[data.draw(st.integers(0, len(changed) - 1))] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(changed)))
    return [bytes(changed), bytes(changed[:cut])]


@pytest.fixture(scope="session")
def only_protocol_error() -> Callable[[Callable[[bytes], object], bytes], None]:
    return assert_only_protocol_error


@pytest.fixture(scope="session")
def mutations() -> Callable[[bytes, st.DataObject], list[bytes]]:
    return mutate
