"""Creates one virtual environment per peer simulator, OUTSIDE this repository, and installs it.

The peers are what a user would otherwise pick: JaxMARL (JAX, MPE ``simple_spread`` and its
MAPPO-RNN baseline) and VMAS (PyTorch, ``flocking``). Each gets its own venv under ``--root``
(default ``~/.cache/stigmax-peers/<name>``) so nothing touches the project's ``.venv``. Versions are
pinned; JaxMARL gets the same ``jax``/``jaxlib`` as the interpreter running this script (so a JAX
peer and stigmax compile with the same XLA), VMAS a CPU build of torch when one is reachable
(``--torch-index``, or a ``+cpu`` wheel on pip's find-links; PyPI's default Linux torch bundles CUDA).

JaxMARL's MAPPO-RNN is not in the wheel (it lives in the repository's ``baselines/``); its
benchmark takes a checkout's path instead (see ``bench_peers.py --jaxmarl-repo``). Its imports of
``wandb`` and ``hydra`` are stubbed there, so only ``distrax`` and ``optax`` are installed here.

Usage: ``python benchmarks/peers/install.py [--root DIR] [--only jaxmarl|vmas]``.
"""

from __future__ import annotations

import argparse
import subprocess
import venv
from importlib import metadata
from pathlib import Path

DEFAULT_ROOT = Path.home() / ".cache" / "stigmax-peers"
JAXMARL_VERSION = "0.2.0"
VMAS_VERSION = "1.5.2"
TORCH_VERSION = "2.13.0"  # the newest torch VMAS 1.5.2 runs with here; a +cpu local build wins


def requirements(name: str) -> list[str]:
    """The pinned pip requirements of peer ``name``."""
    if name == "jaxmarl":
        jax_v = metadata.version("jax")
        return [
            f"jaxmarl=={JAXMARL_VERSION}",
            f"jax=={jax_v}",
            f"jaxlib=={metadata.version('jaxlib')}",
            "distrax",
            "optax",
        ]
    if name == "vmas":
        return [f"vmas=={VMAS_VERSION}", f"torch=={TORCH_VERSION}"]
    raise ValueError(f"unknown peer {name!r}; known: jaxmarl, vmas")


def venv_python(root: Path, name: str) -> Path:
    """The interpreter of peer ``name``'s venv under ``root``."""
    return root / name / "bin" / "python"


def install(root: Path, name: str, torch_index: str | None = None) -> Path:
    """Creates ``root/name`` (if missing) and pip-installs the peer's pinned requirements into it."""
    repo = Path(__file__).resolve().parents[2]
    target = (root / name).resolve()
    if target == repo or repo in target.parents:
        raise ValueError(f"peer venvs live outside the repository, not in {target}")
    if not venv_python(root, name).exists():
        venv.EnvBuilder(with_pip=True, clear=False).create(target)
    cmd = [str(venv_python(root, name)), "-m", "pip", "install", "--quiet", *requirements(name)]
    if name == "vmas" and torch_index:
        cmd += ["--extra-index-url", torch_index]
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)
    return venv_python(root, name)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--only", choices=["jaxmarl", "vmas"], action="append")
    parser.add_argument("--torch-index", help="extra pip index with CPU-only torch wheels")
    args = parser.parse_args()
    for name in args.only or ["jaxmarl", "vmas"]:
        py = install(args.root.expanduser(), name, args.torch_index)
        print(f"{name}: {py}", flush=True)


if __name__ == "__main__":
    main()
