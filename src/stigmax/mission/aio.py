"""How a Mission Control process runs: on uvloop (libuv) where it exists, else asyncio's own
loop, and with the objects alive at start-up frozen out of the cyclic garbage collector.

uvloop makes every socket read, write and wake-up of the server cheaper; at hundreds of robots
that is a large part of the server's CPU. A full collection of a process that has imported JAX
walks every object JAX and XLA made and stalls the event loop for 150-200 ms on a 2-core
machine, several times a minute under load: every robot's ack waits that long ("Measured load"
in docs/mission.md). No JAX here: the robot side may use this module too.
"""

from __future__ import annotations

import asyncio
import gc
import sys
from collections.abc import Coroutine
from typing import Any, TypeVar

__all__ = ["run", "settle_gc"]

T = TypeVar("T")


def run(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on a uvloop event loop (asyncio's default loop on Windows, where
    uvloop does not exist)."""
    if sys.platform == "win32":
        return asyncio.run(main)
    import uvloop

    return uvloop.run(main)


def settle_gc() -> None:
    """Collects once, then freezes what survived (``gc.freeze``): later collections leave the
    start-up objects (JAX's modules, the compiled field tick) alone, so a full collection costs
    a fraction of a millisecond instead of a stall of the event loop.

    For a server process once it is up (``stigmax mission-control`` calls it after the field
    tick is compiled); objects frozen are never freed, so call it once, not per connection.
    """
    gc.collect()
    gc.freeze()
