"""Ctrl-C and SIGTERM as the cuvr commands see them, through numba's compiled code."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def interrupts_unwrapped() -> Iterator[None]:
    """Raise a KeyboardInterrupt that numba wrapped as the interrupt itself.

    A signal's Python handler runs at the next bytecode, which may be inside a callback that
    compiled code makes (the first call of a cached kernel unpickles its environment). The
    dispatcher then returns with the interrupt pending, and Python reports a SystemError,
    "returned a result with an exception set", caused by it: a traceback where Ctrl-C meant
    "stop", and none of the command's own clean-up message."""
    try:
        yield
    except SystemError as error:
        if not isinstance(error.__cause__, KeyboardInterrupt):
            raise
        raise error.__cause__ from None
