"""The event loop Mission Control runs on: uvloop (libuv) where it exists, else asyncio's own.

uvloop makes every socket read, write and wake-up of the server cheaper; at hundreds of robots
that is a large part of the server's CPU ("Measured load" in docs/mission.md). No JAX here: the
robot side may use it too.
"""

from __future__ import annotations

import asyncio
import sys
from collections.abc import Coroutine
from typing import Any, TypeVar

__all__ = ["run"]

T = TypeVar("T")


def run(main: Coroutine[Any, Any, T]) -> T:
    """``asyncio.run(main)`` on a uvloop event loop (asyncio's default loop on Windows, where
    uvloop does not exist)."""
    if sys.platform == "win32":
        return asyncio.run(main)
    import uvloop

    return uvloop.run(main)
