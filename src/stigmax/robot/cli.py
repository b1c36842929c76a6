"""``stigmax robot``: run a policy on a real robot, or on a swarm of simulated ones.

A real robot drives its ESP32 over ``--serial``; ``--simulated N`` runs N full robot stacks
against simulated ESP32s and a shared food world; ``--print-mission-config`` prints the matching
Mission Control settings. Usage examples are in ``docs/robot.md``. :func:`main_robot_install` is
the ``stigmax`` command of the robot install (``stigmax-robot``), which has only this subcommand.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from stigmax.robot.runtime import OnnxPolicy, RobotPolicy, RulesPolicy, SimParams

__all__ = [
    "build_parser",
    "load_policy_factory",
    "main_robot",
    "main_robot_install",
    "robot_params",
]

TOKEN_ENV = "STIGMAX_ROBOT_TOKEN"


def build_parser() -> argparse.ArgumentParser:
    """Arguments of ``stigmax robot``."""
    p = argparse.ArgumentParser(
        prog="stigmax robot",
        description="Run a foraging policy on a real robot or on simulated robots.",
    )
    p.add_argument("--policy", required=True, help="'rules' or an ONNX file (stigmax export)")
    p.add_argument(
        "--server", help="Mission Control robot URL, ws://HOST:PORT/robot or wss://HOST:PORT/robot"
    )
    p.add_argument(
        "--tls-ca",
        metavar="FILE",
        help="PEM CA certificate a wss:// server's certificate must verify against "
        "(default: the system's CAs)",
    )
    p.add_argument(
        "--arena-size",
        type=float,
        help="side of the real (or simulated) arena in m (default: the policy's, 20 m)",
    )
    p.add_argument("--dt", type=float, default=0.1, help="control period in s (default 0.1)")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--seed", type=int, default=0, help="simulated layout and noise seed")
    p.add_argument(
        "--print-mission-config",
        action="store_true",
        help="print the matching Mission Control settings (JSON) and exit",
    )
    p.add_argument(
        "--print-layout",
        action="store_true",
        help="print foraging-v0's layout (--seed, --arena-size) as a --layout file and exit",
    )
    real = p.add_argument_group("a real robot")
    real.add_argument("--serial", metavar="PORT", help="the ESP32's serial port")
    real.add_argument("--baud", type=int, default=115200)
    real.add_argument("--id", dest="robot_id", help="this robot's id")
    real.add_argument("--token-file", help=f"file holding the robot's token (or ${TOKEN_ENV})")
    real.add_argument(
        "--food-sensor",
        metavar="MODULE:FUNC",
        help="a callable returning a stigmax.robot.runtime.FoodReading or None (your camera)",
    )
    sim = p.add_argument_group("simulated robots")
    sim.add_argument("--simulated", type=int, metavar="N", help="run N simulated robots")
    sim.add_argument("--tokens", metavar="FILE", help="YAML/JSON robot_id -> token (first N)")
    sim.add_argument("--until-delivered", type=int, help="stop once this many items are home")
    sim.add_argument(
        "--layout",
        metavar="FILE",
        help="arena of the simulated robots (JSON/YAML, see --print-layout; default: "
        "foraging-v0's layout, which needs the full install)",
    )
    p.add_argument("--log-level", default="WARNING", help="Python logging level")
    return p


def load_policy_factory(spec: str, seed: int = 0) -> tuple[Callable[[int], RobotPolicy], SimParams]:
    """``(i -> a new policy for robot i, the policy's unscaled SimParams)`` for ``rules`` or an
    ONNX file. ``seed`` varies the rules' random walk between runs (robot ``i`` of run ``seed``
    gets its own stream)."""
    if spec == "rules":
        base = SimParams()
        return (
            lambda i: RulesPolicy(antenna_angle=base.antenna_angle, seed=seed * 100_003 + i)
        ), base
    path = Path(spec)
    if path.suffix != ".onnx" or not path.is_file():
        raise ValueError(f"--policy {spec!r}: allowed are 'rules' or an existing .onnx file")
    first: list[OnnxPolicy] = [OnnxPolicy(path)]  # read once for its SimParams, handed out once
    base = first[0].sim_params or SimParams()

    def factory(i: int) -> RobotPolicy:
        return first.pop() if first else OnnxPolicy(path)

    return factory, base


def robot_params(base: SimParams, arena_size: float | None, dt: float) -> SimParams:
    """The policy's constants at the robots' scale and control period."""
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"--dt must be > 0 s, got {dt!r}")
    size = base.arena_size if arena_size is None else arena_size
    if not (math.isfinite(size) and size > 0):
        raise ValueError(f"--arena-size must be > 0 m, got {arena_size!r}")
    return base.scaled(size / base.arena_size, dt=dt)


def _read_tokens(path: str) -> dict[str, str]:
    from stigmax.mission.config import load_tokens

    return dict(load_tokens(path))


def _robot_token(args: argparse.Namespace) -> str:
    if args.token_file:
        token = Path(args.token_file).read_text(encoding="utf-8").strip()
    else:
        token = os.environ.get(TOKEN_ENV, "")
    if not token:
        raise ValueError(f"no token: give --token-file FILE or set ${TOKEN_ENV}")
    return token


def _food_sensor(spec: str | None) -> Callable[[], Any] | None:
    if spec is None:
        return None
    module, _, name = spec.partition(":")
    if not module or not name:
        raise ValueError(f"--food-sensor {spec!r}: allowed form is MODULE:FUNC")
    fn = getattr(importlib.import_module(module), name, None)
    if not callable(fn):
        raise ValueError(f"--food-sensor {spec!r}: {module} has no callable {name!r}")
    return fn


def _foraging_layout(seed: int, params: SimParams) -> Any:
    """foraging-v0's layout after a reset with ``seed``, scaled to the robots' arena (JAX)."""
    from stigmax.robot.world import Layout

    try:
        from stigmax import make  # lazy: imports the simulator's registry (JAX) on first use
    except ModuleNotFoundError as e:  # the robot install has no simulator
        raise ValueError(
            "simulated robots default to foraging-v0's layout, which needs the simulator (the "
            f"full install, `pip install stigmax`: {e.name} is missing); with the robot install "
            "give --layout FILE (write one with `stigmax robot --print-layout` on any machine "
            "with the full install, or by hand: docs/robot.md)"
        ) from None
    scale = params.arena_size / SimParams().arena_size
    return Layout.from_env(make("foraging-v0"), seed=seed, scale=scale)


def _run_simulated(args: argparse.Namespace, factory: Any, params: SimParams) -> int:
    from stigmax.robot.swarm import run_simulated_swarm
    from stigmax.robot.world import Layout

    n = args.simulated
    if n < 1:
        raise ValueError(f"--simulated must be >= 1 robots, got {n}")
    if args.duration is None and args.until_delivered is None:
        raise ValueError("simulated robots need --duration S or --until-delivered K")
    if args.tokens:
        tokens = _read_tokens(args.tokens)
    elif args.server is None:
        tokens = {f"sim{i}": "" for i in range(n)}
    else:
        raise ValueError("--simulated with --server needs --tokens FILE (robot_id -> token)")
    if len(tokens) < n:
        raise ValueError(f"--tokens {args.tokens} holds {len(tokens)} robots, --simulated {n}")
    chosen = dict(list(tokens.items())[:n])
    if args.layout:
        layout = Layout.load(args.layout)
        if not math.isclose(layout.arena_size, params.arena_size, rel_tol=1e-6):
            raise ValueError(
                f"--layout {args.layout}: arena_size {layout.arena_size} m, the robots' arena "
                f"is {params.arena_size} m (--arena-size)"
            )
    else:
        layout = _foraging_layout(args.seed, params)

    def progress(world: Any, seconds: float) -> None:
        print(f"{seconds:6.1f} s  delivered {world.delivered:3d}  picked up {world.pickups:3d}")

    result = run_simulated_swarm(
        args.server,
        chosen,
        factory,
        params,
        layout,
        duration_s=args.duration,
        until_delivered=args.until_delivered,
        seed=args.seed,
        progress=progress,
        tls_ca=args.tls_ca,
    )
    print(result.summary())
    for err in result.errors:
        print(f"error: {err}", file=sys.stderr)
    return 1 if result.errors or result.unacked else 0


def _run_real(args: argparse.Namespace, factory: Any, params: SimParams) -> int:
    from stigmax.robot.runtime import ObservationBuilder, RobotRuntime, RuntimeConfig
    from stigmax.robot.serial_link import open_link

    if not args.robot_id:
        raise ValueError("a real robot needs --id ROBOT_ID")
    mission = None
    if args.server:
        from stigmax.robot.mission_link import MissionLink

        mission = MissionLink(args.server, args.robot_id, _robot_token(args), tls_ca=args.tls_ca)
        mission.connect()
        mission.check_params(params)
    link = open_link(args.serial, args.baud)
    link.ping()
    runtime = RobotRuntime(
        factory(0),
        ObservationBuilder(params),
        link,
        mission,
        config=RuntimeConfig(contact_distance=params.agent_radius * 1.05),
        food_sensor=_food_sensor(args.food_sensor),
    )
    steps = None if args.duration is None else max(1, round(args.duration / params.dt))
    signal.signal(signal.SIGTERM, lambda *_: (_ for _ in ()).throw(KeyboardInterrupt()))
    try:
        runtime.run(steps)
    except KeyboardInterrupt:
        pass
    finally:
        link.stop()  # motors off before anything else
        link.close()
        if mission is not None:
            left = mission.close()
            if left:
                print(f"warning: {left} deposits were never acknowledged", file=sys.stderr)
    print(f"{runtime.steps} control steps; serial {link.stats}")
    return 0


def main_robot(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``stigmax robot``; errors print one line and return 2."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")
    try:
        factory, base = load_policy_factory(args.policy, args.seed)
        params = robot_params(base, args.arena_size, args.dt)
        if args.print_mission_config:
            print(json.dumps(params.mission_config(), indent=2))
            return 0
        if args.print_layout:
            print(json.dumps(_foraging_layout(args.seed, params).to_dict()))
            return 0
        if args.tls_ca is not None and not (args.server or "").lower().startswith("wss://"):
            raise ValueError(f"--tls-ca {args.tls_ca} needs a --server wss://HOST:PORT/robot")
        if (args.simulated is None) == (args.serial is None):
            raise ValueError("give exactly one of --serial PORT (a real robot) or --simulated N")
        if args.simulated is not None:
            return _run_simulated(args, factory, params)
        return _run_real(args, factory, params)
    except (ValueError, OSError, RuntimeError) as exc:
        print(f"stigmax robot: error: {exc}", file=sys.stderr)
        return 2


def main_robot_install(argv: Sequence[str] | None = None) -> int:
    """The ``stigmax`` command of the robot install: ``stigmax robot ...`` only (the other
    commands need the simulator, i.e. the full ``pip install stigmax``)."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["robot"]:
        return main_robot(argv[1:])
    usage = (
        "usage: stigmax robot --policy POLICY ... (see 'stigmax robot --help'); the robot "
        "install (stigmax-robot) has only this command, the others need the full framework: "
        "pip install stigmax"
    )
    if argv[:1] in (["-h"], ["--help"]):
        print(usage)
        return 0
    shown = f"'{argv[0]}' is not part of the robot install; " if argv else ""
    print(f"stigmax: {shown}{usage}", file=sys.stderr)
    return 2
