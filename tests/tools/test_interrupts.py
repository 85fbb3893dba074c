"""A stop signal that lands while numba's compiled code is in a Python callback.

CI saw it: Ctrl-C during `cuvr-world import-doom` arrived while a cached picture decoder's
first call unpickled its environment, and the command ended in a SystemError traceback,
exit 1. Here the signal is sent from inside that very callback, so it lands there every time.
"""

import argparse
import signal

import numba
import numpy as np
import pytest
from numba import cloudpickle
from numba.core import serialize

from tools import client_cli, world_cli
from tools.interrupts import interrupts_unwrapped


@pytest.fixture
def signal_in_unpickle(monkeypatch):
    """A fresh kernel whose first call gets `sig` from inside numba's unpickle callback."""

    def arm(sig: signal.Signals):
        @numba.njit
        def decode(n):
            return np.zeros(n, np.int16), -1

        decode.compile("(int64,)")  # its first call unpickles what it returns with

        class SignalledPickle:
            @staticmethod
            def loads(data: bytes):
                monkeypatch.setattr(serialize, "cloudpickle", cloudpickle)
                signal.raise_signal(sig)
                return cloudpickle.loads(data)

        # numba keeps its own reference to `_numba_unpickle`, but that looks its loader up
        monkeypatch.setattr(serialize, "cloudpickle", SignalledPickle)
        return lambda: decode(4)

    handlers = {signal.SIGINT: signal.default_int_handler, signal.SIGTERM: world_cli._terminate}
    previous = {sig: signal.signal(sig, handler) for sig, handler in handlers.items()}
    yield arm
    for sig, handler in previous.items():
        signal.signal(sig, handler)


def test_numba_reports_such_an_interrupt_as_a_system_error(signal_in_unpickle):
    """The trigger is real: without unwrapping the interrupt arrives disguised."""
    call = signal_in_unpickle(signal.SIGINT)
    with pytest.raises(SystemError) as raised:
        call()
    assert isinstance(raised.value.__cause__, KeyboardInterrupt)


def test_unwrapping_raises_the_interrupt_itself(signal_in_unpickle):
    call = signal_in_unpickle(signal.SIGINT)
    with pytest.raises(KeyboardInterrupt), interrupts_unwrapped():
        call()


def test_other_system_errors_pass_unchanged():
    with pytest.raises(SystemError, match="not an interrupt"), interrupts_unwrapped():
        raise SystemError("not an interrupt")


@pytest.mark.parametrize(
    ("sig", "code", "said"),
    [(signal.SIGINT, 130, "interrupted"), (signal.SIGTERM, 143, "terminated")],
)
def test_cuvr_world_ends_as_its_own_interrupt_does(signal_in_unpickle, capsys, sig, code, said):
    call = signal_in_unpickle(sig)
    args = argparse.Namespace(command="import-doom", run=lambda args: call())
    assert world_cli._run(args) == code
    assert capsys.readouterr().err == f"cuvr-world import-doom: {said}\n"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_cuvr_client_stops_quietly_as_its_own_interrupt_does(
    signal_in_unpickle, monkeypatch, capsys, sig
):
    # The client's run, from the session onwards, is the kernel call the signal lands in.
    call = signal_in_unpickle(sig)
    monkeypatch.setattr(client_cli, "_run", lambda args: call())
    argv = ["--server", "http://127.0.0.1:9", "--world", "w", "--name", "ada", "--headless"]
    assert client_cli.main(argv) == client_cli.EXIT_OK
    assert capsys.readouterr().err == ""
