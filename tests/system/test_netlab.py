"""The test network itself: multicast crosses the bridge, membership is per host, loss bites."""

import subprocess
import sys

import pytest

pytestmark = pytest.mark.system

GROUP, PORT = "239.255.77.1", 47000

# Counts until its stdin closes (the sender is done), then until 0.2 s pass with nothing left
# to read: however slowly a loaded machine starts the sender, nothing it sends is missed.
RECEIVER = """
import select, sys
from protocol import multicast
interface, group, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
sock = multicast.open_receiver(port, interface)
if group != "-":
    multicast.join(sock, group, interface)
print("ready", flush=True)
count, watched = 0, [sock, sys.stdin]
while True:
    readable = select.select(watched, [], [], 0.2)[0]
    if sock in readable:
        sock.recv(2048)
        count += 1
    elif len(watched) == 1:
        break
    if sys.stdin in readable:
        watched = [sock]
print(count, flush=True)
"""

SENDER = """
import sys, time
from protocol import multicast
interface, group, port, count = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
sock = multicast.open_sender(interface, ttl=1)
for i in range(count):
    sock.sendto(i.to_bytes(4, "big"), (group, port))
    time.sleep(0.002)
"""


def start_receiver(host, group: str) -> subprocess.Popen:
    process = host.python("-c", RECEIVER, host.address, group, str(PORT), stdin=subprocess.PIPE,
                          stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert process.stdout.readline().strip() == "ready"
    return process


def received(receiver: subprocess.Popen) -> int:
    """What a receiver counted, once told the sending is over (its stdin closed)."""
    return int(receiver.communicate(timeout=10)[0].split()[-1])


def test_multicast_crosses_the_bridge_only_to_members(lab):
    sender, member, other_member, outsider = lab.hosts
    receivers = [start_receiver(member, GROUP), start_receiver(other_member, GROUP),
                 start_receiver(outsider, "-")]  # fmt: skip
    sent = 300
    subprocess.run(sender.command(sys.executable, "-c", SENDER, sender.address, GROUP, str(PORT),
                                  str(sent)), check=True)  # fmt: skip
    counts = [received(r) for r in receivers]
    assert counts[0] == sent
    assert counts[1] == sent
    assert counts[2] == 0  # bound to the port but not joined: nothing reaches its socket


def test_nftables_loss_drops_about_the_share_asked_for(lab):
    sender, lossy = lab.hosts[0], lab.hosts[1]
    lossy.drop_incoming(30)
    receiver = start_receiver(lossy, GROUP)
    sent = 1000
    subprocess.run(sender.command(sys.executable, "-c", SENDER, sender.address, GROUP, str(PORT),
                                  str(sent)), check=True)  # fmt: skip
    kept = received(receiver)
    # Binomial(1000, 0.7): mean 700, sd 14.5; six sd either side.
    assert 613 <= kept <= 787
