"""Private network namespaces with nothing but loopback, for multicast that must not leave.

python-can's ``udp_multicast`` interface sends to a multicast group; on a host
that would reach the local network. Inside a namespace made here the only
interface is ``lo`` with a multicast route, so the traffic cannot leave the
machine. Needs root and ``ip`` (iproute2); :func:`available` says why not.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager

#: The IPv4 multicast group used inside the namespaces (python-can's default).
GROUP_V4 = "239.74.163.2"


def outside_interfaces() -> list[str]:
    """The network interfaces of this process's namespace other than loopback.

    Empty inside a namespace made by :func:`private_namespace`; on a host,
    the interfaces a multicast packet could leave by."""
    import socket

    return sorted(name for _, name in socket.if_nameindex() if name != "lo")


#: How to make a private namespace by hand and run a command in it.
NETNS_RECIPE = (
    "sudo ip netns add petrel && sudo ip netns exec petrel ip link set lo up"
    " && sudo ip netns exec petrel ip link set lo multicast on"
    " && sudo ip netns exec petrel ip route add 224.0.0.0/4 dev lo;"
    " then: sudo ip netns exec petrel .venv/bin/hil ..."
)


def available() -> tuple[bool, str]:
    """(True, "") if namespaces can be made here, else (False, the reason)."""
    if os.geteuid() != 0:
        return False, "network namespaces need root"
    if shutil.which("ip") is None:
        return False, "the 'ip' command (iproute2) is not installed"
    probe = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        return False, f"'ip netns' does not work here: {probe.stderr.strip()}"
    return True, ""


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, text=True)


@contextmanager
def private_namespace(prefix: str = "petrel") -> Iterator[str]:
    """A fresh namespace with ``lo`` up, multicast on, and 224.0.0.0/4 routed to ``lo``."""
    ok, why = available()
    if not ok:
        raise RuntimeError(why)
    name = f"{prefix}-{uuid.uuid4().hex[:8]}"
    _ip("netns", "add", name)
    try:
        _ip("netns", "exec", name, "ip", "link", "set", "lo", "up")
        _ip("netns", "exec", name, "ip", "link", "set", "lo", "multicast", "on")
        _ip("netns", "exec", name, "ip", "route", "add", "224.0.0.0/4", "dev", "lo")
        yield name
    finally:
        subprocess.run(["ip", "netns", "del", name], check=False, capture_output=True)


def in_namespace(name: str, argv: Sequence[str]) -> list[str]:
    """The command line that runs ``argv`` inside namespace ``name``."""
    return ["ip", "netns", "exec", name, *argv]
