"""``stigmax mission-control``: its arguments, and serving until SIGINT/SIGTERM.

JAX is imported only once the arguments are valid (the server compiles its field tick).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import logging
import os
import signal
import sys
from pathlib import Path
from typing import Any, Final

from stigmax.mission import aio
from stigmax.mission.config import MissionConfig, is_loopback, load_tokens

__all__ = ["OPERATOR_TOKEN_ENV", "build_parser", "config_from_args", "main_mission_control"]

OPERATOR_TOKEN_ENV: Final = "STIGMAX_OPERATOR_TOKEN"
"""Environment variable the CLI reads the operator token from (keeps it out of ``ps``)."""


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``stigmax mission-control``."""
    p = argparse.ArgumentParser(
        prog="stigmax mission-control",
        description="Serve the shared pheromone field to real robots, with a live dashboard.",
    )
    p.add_argument("--config", help="YAML/JSON file with MissionConfig fields")
    p.add_argument("--host", help="interface to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="TCP port (0: pick a free one)")
    p.add_argument("--data-dir", help="directory of the mission store and snapshots")
    p.add_argument("--tokens", metavar="FILE", help="YAML/JSON mapping robot_id -> token")
    p.add_argument(
        "--operator-token",
        help=f"secret for the dashboard buttons (default: ${OPERATOR_TOKEN_ENV})",
    )
    p.add_argument(
        "--tls-cert",
        metavar="FILE",
        help="PEM certificate (chain): serve wss:// and https:// (needs --tls-key)",
    )
    p.add_argument("--tls-key", metavar="FILE", help="PEM private key of --tls-cert")
    p.add_argument("--log-level", default="WARNING", help="Python logging level")
    return p


def config_from_args(args: argparse.Namespace) -> MissionConfig:
    """The config file, then command-line overrides (re-validated)."""
    cfg = MissionConfig.from_file(args.config) if args.config else MissionConfig()
    overrides: dict[str, Any] = {}
    if args.host is not None:
        overrides["host"] = args.host
    if args.port is not None:
        overrides["port"] = args.port
    if args.data_dir is not None:
        overrides["data_dir"] = Path(args.data_dir)
    if args.tokens is not None:
        overrides["robot_tokens"] = {**cfg.robot_tokens, **load_tokens(args.tokens)}
    for name in ("tls_cert", "tls_key"):
        if getattr(args, name) is not None:
            overrides[name] = Path(getattr(args, name))
    token = args.operator_token or os.environ.get(OPERATOR_TOKEN_ENV)
    if token:
        overrides["operator_token"] = token
    return dataclasses.replace(cfg, **overrides) if overrides else cfg


async def _serve(cfg: MissionConfig) -> None:
    from stigmax.mission.server import MissionControl

    loop = asyncio.get_running_loop()
    done = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, done.set)
    async with MissionControl(cfg) as mc:
        aio.settle_gc()  # the server is up: a full GC must not stall the loop (see aio)
        if not is_loopback(cfg.host) and not cfg.tls:
            print(
                f"warning: listening on {cfg.host} without TLS; tokens travel in clear over "
                "ws://: give --tls-cert and --tls-key (or use a VPN)",
                file=sys.stderr,
            )
        if not cfg.robot_tokens:
            print("warning: no robot tokens configured; no robot can connect", file=sys.stderr)
        print(f"Mission Control dashboard: {mc.dashboard_url}", flush=True)
        print(f"robots connect to: {mc.url}", flush=True)
        await done.wait()


def main_mission_control(argv: list[str] | None = None) -> int:
    """``stigmax mission-control``: serve until SIGINT/SIGTERM; prints the dashboard URL."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=getattr(logging, str(args.log_level).upper(), logging.WARNING))
    try:
        cfg = config_from_args(args)
        cfg.tls_context()  # a bad certificate or key fails here, before JAX is imported
    except ValueError as err:
        print(f"stigmax mission-control: error: {err}", file=sys.stderr)
        return 2
    from stigmax.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    try:
        aio.run(_serve(cfg))  # on uvloop: see stigmax.mission.aio
    except ValueError as err:  # e.g. a data_dir written with another geometry
        print(f"stigmax mission-control: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:  # port in use, permission denied
        print(f"stigmax mission-control: cannot serve: {err}", file=sys.stderr)
        return 1
    return 0
