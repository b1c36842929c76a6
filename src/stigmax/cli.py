"""The ``stigmax`` command: list, run, view, train, bench and demo.

Every command is a thin shell over library functions (``stigmax.make``, ``make_policy``,
``rollout.evaluate``, ``render``), so what the CLI does a script can do too.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import yaml

from stigmax.fileio import atomic_write_text


def parse_overrides(pairs: list[str] | None) -> dict[str, Any]:
    """Turns ``["key=value", ...]`` into a dict, parsing each value as YAML (numbers, booleans)."""
    out: dict[str, Any] = {}
    for pair in pairs or []:
        if "=" not in pair:
            raise SystemExit(f"--set expects key=value, got {pair!r}")
        key, value = pair.split("=", 1)
        out[key.strip()] = yaml.safe_load(value)
    return out


def record_video(
    env: Any,
    policy: Any,
    seed: int,
    path: Path,
    steps: int,
    fps: int = 20,
    params: Any = None,
    every: int = 1,
) -> Path:
    """Rolls out one environment for ``steps`` steps and writes every ``every``-th state as a frame
    of an MP4 or GIF (``every`` > 1 for scenarios with short control steps, such as boxes-v0's
    32 ms: a frame per step would play 480 s episodes for minutes)."""
    if every < 1:
        raise ValueError(f"--video-every must be >= 1, got {every}")
    import jax

    from stigmax.evaluation.rollout import rollout_states
    from stigmax.render.frames import render_frame
    from stigmax.render.video import write_video

    states = rollout_states(env, policy, jax.random.key(seed), steps, params)
    frames = (render_frame(env.render_scene(s, params)) for s in states[::every])
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with fork+exec; JAX warns about any fork, but nothing runs
        # between the fork and the exec, so the deadlock it warns of cannot happen here.
        warnings.filterwarnings(
            "ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning
        )
        return write_video(frames, path, fps=fps)


def make_cli_policy(
    name: str, env: Any, sample: bool = False, modules: list[str] | None = None
) -> Any:
    """A scripted policy by name, or a trained run, greedy unless ``sample`` (``--sample``).

    ``modules`` (``--module ARG=VALUE``) are keyword arguments of a composite policy such as
    ``boxes_fsm``: each value a registered module name or a trained run directory.
    """
    from stigmax.training import is_run_dir, make_policy

    kwargs: dict[str, Any] = {"deterministic": False} if sample and is_run_dir(name) else {}
    for item in modules or []:
        arg, sep, value = item.partition("=")
        if not sep or not arg or not value:
            raise ValueError(f"--module expects ARG=VALUE (e.g. search=runs/x), got {item!r}")
        kwargs[arg] = value
    return make_policy(name, env, **kwargs)


def evaluate_policies(
    env_id: str,
    policies: list[str],
    episodes: int,
    seed: int,
    overrides: dict[str, Any],
    conditions: dict[str, dict[str, Any]] | None = None,
    sample: bool = False,
    modules: list[str] | None = None,
) -> dict[str, dict[str, Any]]:
    """Evaluates each policy (under each named param condition) on the same episode keys."""
    import jax

    import stigmax
    from stigmax.evaluation.rollout import evaluate
    from stigmax.evaluation.summary import summarize

    env = stigmax.make(env_id, **overrides)
    lead = env.default_metric  # the metric the printed summary line shows
    conditions = conditions or {"": {}}
    results: dict[str, dict[str, Any]] = {}
    for name in policies:
        policy = make_cli_policy(name, env, sample, modules)
        for cond, changes in conditions.items():
            params = env.replace_params(**changes)
            t0 = time.perf_counter()
            metrics = evaluate(env, policy, jax.random.key(seed), episodes, params)
            label = f"{name}{'/' + cond if cond else ''}"
            results[label] = {
                "policy": name,
                "condition": cond,
                "seconds": time.perf_counter() - t0,
                "episodes": {k: v.tolist() for k, v in metrics.items()},
                "summary": {k: summarize(v) for k, v in metrics.items()},
            }
            s = results[label]["summary"][lead]
            print(
                f"  {label:<24} {lead} mean {s['mean']:8.2f}  95% CI [{s['ci95_low']:.2f}, {s['ci95_high']:.2f}]"
            )
    return results


def cmd_list(args: argparse.Namespace) -> int:
    import stigmax
    from stigmax.core.registry import spec
    from stigmax.policies import list_policies

    print("environments:")
    for env_id in stigmax.list_envs():
        print(f"  {env_id:<16} {spec(env_id).description}")
    print("policies:")
    for name in list_policies():
        print(f"  {name}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    import stigmax

    overrides = parse_overrides(args.set)
    out = Path(args.out)
    print(f"{args.env_id}: {args.policy} policy, {args.episodes} episodes, seed {args.seed}")
    results = evaluate_policies(
        args.env_id,
        [args.policy],
        args.episodes,
        args.seed,
        overrides,
        sample=args.sample,
        modules=args.module,
    )
    atomic_write_text(out / "metrics.json", json.dumps(results, indent=2))
    print(f"metrics: {out / 'metrics.json'}")
    if args.video:
        env = stigmax.make(args.env_id, **overrides)
        path = record_video(
            env,
            make_cli_policy(args.policy, env, args.sample, args.module),
            args.seed,
            Path(args.video),
            args.video_steps or int(env.default_params.max_steps),
            args.fps,
            every=args.video_every,
        )
        print(f"video: {path}")
    return 0


def cmd_view(args: argparse.Namespace) -> int:
    import jax

    import stigmax
    from stigmax.render.frames import render_frame
    from stigmax.render.viewer import Viewer

    env = stigmax.make(args.env_id, **parse_overrides(args.set))
    policy = make_cli_policy(args.policy, env, args.sample, args.module)
    params = env.default_params
    step = jax.jit(lambda k, s, a: env.step(k, s, a, params))
    act = jax.jit(policy.act)
    key = jax.random.key(args.seed)
    obs, state = env.reset(key, params)
    carry = policy.init_carry(env.num_agents)
    with Viewer(title=f"stigmax {args.env_id} ({args.policy})", fps=args.fps) as viewer:
        for t in range(args.steps):
            k_act, k_env = jax.random.split(jax.random.fold_in(key, t))
            actions, carry = act(k_act, obs, carry)
            obs, state, _, _, _, info = step(k_env, state, actions)
            carry = policy.reset_carry(carry, info["episode_done"])
            if not viewer.show(render_frame(env.render_scene(state, params))):
                break
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from stigmax.training import train

    overrides = parse_overrides(args.set)
    if args.resume is None and args.config is None:
        raise SystemExit("stigmax train: give a CONFIG file or --resume RUN")
    if args.seeds is not None:
        from stigmax.training.seeds import train_seeds

        if args.resume is not None:
            raise SystemExit(
                "stigmax train: --seeds starts a new batch; resume one seed with --resume OUT/seed_K"
            )
        for run_dir in train_seeds(
            args.config, args.seeds, overrides, out=args.out, max_updates=args.max_updates
        ):
            print(f"run: {run_dir}")
        return 0
    run_dir = train(
        args.config, overrides, out=args.out, resume=args.resume, max_updates=args.max_updates
    )
    print(f"run: {run_dir}")
    return 0


def cmd_experiment(args: argparse.Namespace) -> int:
    """Runs an experiment file: trainings, cells, the tidy table, analyses, figures and report."""
    from stigmax.experiments import load, run_experiment

    exp = load(args.file, quick=args.quick, overrides=parse_overrides(args.set))
    out = (
        Path(args.out)
        if args.out
        else Path("runs/experiments") / (exp.name + ("-quick" if args.quick else ""))
    )
    root = run_experiment(exp, out, executor=args.executor, address=args.address)
    print(f"results: {root / 'results.csv'}\nreport:  {root / 'report.md'}")
    return 0


DEFAULT_SIM_OUT = "benchmarks/results/sim.json"


def cmd_bench(args: argparse.Namespace) -> int:
    """``stigmax bench sim``: one scenario's grid, or ``--all`` scenarios beside the bare kernel."""
    from stigmax.evaluation import bench

    if args.what != "sim":
        raise SystemExit(f"unknown benchmark {args.what!r}; available: sim")
    if args.envs_scale < 1:
        raise ValueError(f"--envs-scale must be >= 1, got {args.envs_scale}")
    if args.all:
        if args.grid:
            raise ValueError("--all runs the fixed suite; --grid is for one scenario")
        out = Path(args.out if args.out != DEFAULT_SIM_OUT else "benchmarks/results/sim_all.json")
        bench.report_all(
            args.repeats,
            out,
            Path(args.kernel) if args.kernel else None,
            timeout_s=args.timeout,
            rounds=args.rounds,
            envs_scale=args.envs_scale,
            quick=args.quick,
        )
        return 0
    if args.grid:
        grid = bench.parse_grid(args.grid)
    else:
        grid = bench.QUICK_GRID if args.quick else bench.DEFAULT_GRID
    bench.report(args.env_id, grid, args.repeats, Path(args.out))
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    """The main job on defaults: train a foraging swarm, compare it with the baselines, report, video.

    The demo is the experiment ``configs/experiments/demo.yaml`` with its one training taken from
    ``--config`` (and ``--set`` overrides): the training run goes to ``OUT/train/mappo/seed0``, the
    tidy table, figures and ``report.md`` to ``OUT``. Running the demo again reuses or resumes the
    run and every finished cell instead of starting over.
    """
    import dataclasses

    from stigmax.experiments import load, run_experiment
    from stigmax.experiments.spec import Training
    from stigmax.policies.learned import LearnedPolicy
    from stigmax.training import load_run

    out = Path(args.out)
    exp = load(args.experiment, overrides={"episodes": args.episodes, "seed": args.seed})
    if len(exp.training) != 1:
        raise ValueError(
            f"{args.experiment}: the demo trains exactly one policy, found {len(exp.training)}"
        )
    ((name, training),) = exp.training.items()
    training = Training(
        name, args.config, {**training.set, **parse_overrides(args.set)}, training.seeds[:1],
        training.factors,
    )  # fmt: skip
    exp = dataclasses.replace(exp, training={name: training})
    print(f"stigmax demo: training {args.config} into {training.run_dir(out, training.seeds[0])}")
    root = run_experiment(exp, out)
    setup, ts = load_run(training.run_dir(out, training.seeds[0]))
    env = setup.env
    learned = LearnedPolicy(env, setup.trainer.actor, ts.actor_params, deterministic=True)
    video = record_video(
        env,
        learned,
        args.seed,
        out / "foraging_learned.mp4",
        int(env.default_params.max_steps),
        fps=25,
    )
    print(
        f"report:  {root / 'report.md'}\nfigures: {root / 'figures'}\n"
        f"results: {root / 'results.csv'}\nvideo:   {video}"
    )
    return 0


def _add_rollout_args(p: argparse.ArgumentParser, *, env_id: bool = True) -> None:
    """Arguments every rollout command shares: scenario, policy, seed and env overrides."""
    if env_id:
        p.add_argument("env_id")
        p.add_argument("--policy", default="rules")
        p.add_argument(
            "--sample",
            action="store_true",
            help="a trained policy samples its actions instead of taking the greedy one",
        )
        p.add_argument(
            "--module",
            action="append",
            metavar="ARG=VALUE",
            help="a module of a composite policy, e.g. --policy boxes_fsm --module "
            "search=RUN_DIR --module transport=boxes_transport_scripted (repeatable)",
        )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="env override (repeatable)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="stigmax", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("list", help="registered environments and policies")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("run", help="roll out a policy, write metrics and optionally a video")
    _add_rollout_args(p)
    p.add_argument("--episodes", type=int, default=16)
    p.add_argument("--out", default="runs/run")
    p.add_argument("--video", help="write a video of one episode (.mp4 or .gif)")
    p.add_argument("--video-steps", type=int, default=0, help="steps (default: one episode)")
    p.add_argument("--video-every", type=int, default=1, help="a frame every N steps")
    p.add_argument("--fps", type=int, default=20)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("view", help="watch a policy live in a window")
    _add_rollout_args(p)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--fps", type=float, default=30.0)
    p.set_defaults(func=cmd_view)

    p = sub.add_parser(
        "train",
        help="train a swarm policy (any registered algorithm: mappo, sac, ddpg) from a YAML config",
    )
    p.add_argument("config", nargs="?", help="train config, e.g. configs/train/foraging.yaml")
    p.add_argument(
        "--set", action="append", metavar="SECTION.KEY=VALUE", help="override (repeatable)"
    )
    p.add_argument("--out", help="run directory (default runs/<env>-<time>)")
    p.add_argument("--resume", metavar="RUN", help="continue RUN from its latest checkpoint")
    p.add_argument("--max-updates", type=int, help="stop after this many updates (resumable)")
    p.add_argument(
        "--seeds",
        metavar="SEEDS",
        help="train these seeds (e.g. 0-9 or 0,3,7) in one vmapped program; seed K goes to "
        "OUT/seed_K",
    )
    p.set_defaults(func=cmd_train)

    p = sub.add_parser(
        "experiment", help="run an experiment file: cells, statistics, figures, report"
    )
    p.add_argument(
        "file", help="experiment YAML, e.g. configs/experiments/stigmergic_foraging.yaml"
    )
    p.add_argument("--executor", choices=["local", "ray"], default="local")
    p.add_argument("--address", help="Ray cluster address (default: a local Ray instance)")
    p.add_argument("--quick", action="store_true", help="the file's reduced version")
    p.add_argument("--out", help="run folder (default runs/experiments/NAME[-quick]); resumes")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="episodes=N, seed=N, env_config.KEY=V or train.SECTION.KEY=V (repeatable)",
    )
    p.set_defaults(func=cmd_experiment)

    # Listed for `stigmax --help`; main() hands their arguments to their modules' own parsers.
    sub.add_parser(
        "mission-control", help="serve the shared pheromone field to robots, with a live dashboard"
    )
    sub.add_parser("export", help="export a trained policy to ONNX (--onnx FILE [--int8])")
    sub.add_parser("robot", help="run a policy on a real robot or on simulated robots")

    p = sub.add_parser("bench", help="benchmarks: sim")
    p.add_argument("what", choices=["sim"])
    p.add_argument("--env-id", default="foraging-v0")
    p.add_argument("--quick", action="store_true", help="small configurations only")
    p.add_argument("--grid", help="configurations as AGENTSxENVS,... (e.g. 8x1,32x64)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument(
        "--out",
        default=DEFAULT_SIM_OUT,
        help="JSON (--all default: benchmarks/results/sim_all.json)",
    )
    p.add_argument(
        "--all", action="store_true", help="every scenario's configurations and the bare kernel"
    )
    p.add_argument(
        "--kernel",
        default="../shared/bench",
        help="directory of kernel_jax.py for --all ('' to skip the kernel)",
    )
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per configuration (--all)")
    p.add_argument("--rounds", type=int, default=1, help="interleaved passes, medians kept (--all)")
    p.add_argument(
        "--envs-scale", type=int, default=1, help="multiply every --all batch (GPU: 64 -> 4,096)"
    )
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("demo", help="the main job: train, compare with the baselines, report")
    p.add_argument("--config", default="configs/train/foraging.yaml", help="train config")
    p.add_argument(
        "--experiment", default="configs/experiments/demo.yaml", help="the comparison to run"
    )
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--episodes", type=int, default=32)
    p.add_argument("--seed", type=int, default=0, help="evaluation seed")
    p.add_argument(
        "--set", action="append", metavar="SECTION.KEY=VALUE", help="train-config override"
    )
    p.set_defaults(func=cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["mission-control"]:
        from stigmax.mission.server import main_mission_control

        return int(main_mission_control(argv[1:]) or 0)
    if argv[:1] == ["export"]:
        from stigmax.export import main_export

        return int(main_export(argv[1:]) or 0)
    if argv[:1] == ["robot"]:
        from stigmax.robot.cli import main_robot

        return int(main_robot(argv[1:]) or 0)
    args = build_parser().parse_args(argv)
    from stigmax.jaxcache import enable_compilation_cache

    enable_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except ValueError as err:  # configuration errors: one clear line, no traceback
        print(f"stigmax: error: {err}", file=sys.stderr)
        return 2
    except FloatingPointError as err:  # the NaN guard of `stigmax train`
        print(f"stigmax: training stopped: {err}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
