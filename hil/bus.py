"""The CAN bus factory: a python-can bus from command-line flags or the ``[can]`` table.

Shared by every command that opens a bus (``hil plant``, ``hil lockstep``,
``hil run``). For ``udp_multicast`` the channel defaults to the project's
multicast group, which must only be used inside a private network namespace
(:mod:`hil.netns`).
"""

from __future__ import annotations

import argparse
import itertools
import threading
from typing import Any

import can

from hil.config import ConfigError
from hil.netns import GROUP_V4, NETNS_RECIPE, outside_interfaces

_channel_ids = itertools.count()


def unique_virtual_channel(prefix: str = "petrel") -> str:
    """A fresh channel name, so concurrent tests never share a virtual bus."""
    return f"{prefix}-{threading.get_ident()}-{next(_channel_ids)}"


def bus_kwargs(
    args: argparse.Namespace,
    table: dict[str, Any] | None = None,
    *,
    default_channel: str = "petrel",
) -> dict[str, Any]:
    """The keyword arguments :func:`open_bus` passes to ``can.Bus``."""
    kwargs: dict[str, Any] = dict(table or {})
    if args.interface is not None:
        kwargs = {"interface": args.interface}
    kwargs.setdefault("interface", "virtual")
    if args.channel is not None:
        kwargs["channel"] = args.channel
    if "channel" not in kwargs:
        kwargs["channel"] = GROUP_V4 if kwargs["interface"] == "udp_multicast" else default_channel
    kwargs.setdefault("receive_own_messages", False)
    return kwargs


def open_bus(
    args: argparse.Namespace,
    table: dict[str, Any] | None = None,
    *,
    default_channel: str = "petrel",
) -> can.BusABC:
    """A python-can bus from the flags, else the configuration's ``[can]`` table.

    Errors become ConfigError naming the flag or field.
    """
    kwargs = bus_kwargs(args, table, default_channel=default_channel)
    where = "--interface" if args.interface is not None else "can.interface"
    if kwargs["interface"] == "udp_multicast":
        outside = outside_interfaces()
        if outside:
            raise ConfigError(
                f"{where} udp_multicast would reach the networks of {', '.join(outside)}:"
                f" run it only inside a private network namespace ({NETNS_RECIPE}),"
                " or use socketcan on a vcan0"
            )
    try:
        return can.Bus(**kwargs)
    except (can.CanError, OSError, ValueError, ImportError, TypeError) as exc:
        where = "--interface/--channel" if args.interface is not None else "[can]"
        raise ConfigError(f"{where} {kwargs}: {' '.join(str(exc).split())}") from exc
