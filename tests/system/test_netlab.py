"""The test network itself: multicast crosses the bridge, membership is per host, loss bites."""

import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.system

GROUP, PORT = "239.255.77.1", 47000

RECEIVER = """
import socket, sys, time
from protocol import multicast
interface, group, port, seconds = sys.argv[1], sys.argv[2], int(sys.argv[3]), float(sys.argv[4])
sock = multicast.open_receiver(port, interface)
if group != "-":
    multicast.join(sock, group, interface)
sock.settimeout(0.2)
print("ready", flush=True)
count, end = 0, time.monotonic() + seconds
while time.monotonic() < end:
    try:
        sock.recv(2048)
        count += 1
    except TimeoutError:
        pass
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


def start_receiver(host, group: str, seconds: float) -> subprocess.Popen:
    process = host.python("-c", RECEIVER, host.address, group, str(PORT), str(seconds),
                          stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert process.stdout.readline().strip() == "ready"
    return process


def test_multicast_crosses_the_bridge_only_to_members(lab):
    sender, member, other_member, outsider = lab.hosts
    receivers = [start_receiver(member, GROUP, 3.0), start_receiver(other_member, GROUP, 3.0),
                 start_receiver(outsider, "-", 3.0)]  # fmt: skip
    time.sleep(0.3)
    sent = 300
    subprocess.run(sender.command(sys.executable, "-c", SENDER, sender.address, GROUP, str(PORT),
                                  str(sent)), check=True)  # fmt: skip
    counts = [int(r.communicate(timeout=10)[0].split()[-1]) for r in receivers]
    assert counts[0] == sent
    assert counts[1] == sent
    assert counts[2] == 0  # bound to the port but not joined: nothing reaches its socket


def test_nftables_loss_drops_about_the_share_asked_for(lab):
    sender, lossy = lab.hosts[0], lab.hosts[1]
    lossy.drop_incoming(30)
    receiver = start_receiver(lossy, GROUP, 4.0)
    time.sleep(0.3)
    sent = 1000
    subprocess.run(sender.command(sys.executable, "-c", SENDER, sender.address, GROUP, str(PORT),
                                  str(sent)), check=True)  # fmt: skip
    received = int(receiver.communicate(timeout=10)[0].split()[-1])
    # Binomial(1000, 0.7): mean 700, sd 14.5; six sd either side.
    assert 613 <= received <= 787
