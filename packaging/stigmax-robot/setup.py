"""stigmax-robot's build: setuptools with the module filter that keeps the simulator out.

The metadata is in pyproject.toml; this file only says which modules of ``stigmax``,
``stigmax.mission`` and ``stigmax.robot`` the wheel takes (everything else in those packages
imports JAX: Mission Control's server, field and store, the training and export CLIs), and keeps
setuptools' egg-info next to this file instead of in ../../src.
"""

from __future__ import annotations

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

HERE = Path(__file__).resolve().parent

ROBOT_MODULES: dict[str, frozenset[str] | None] = {
    "stigmax": frozenset({"__init__", "foraging_layout"}),
    "stigmax.mission": frozenset({"__init__", "client", "config", "messages"}),
    "stigmax.robot": None,  # all of it
}
"""Modules per package (None: every module); tests/test_robot_install.py reads this table."""


class RobotBuildPy(build_py):
    """``build_py`` that takes only :data:`ROBOT_MODULES`."""

    def find_package_modules(self, package: str, package_dir: str) -> list[tuple[str, str, str]]:
        keep = ROBOT_MODULES[package]
        found = super().find_package_modules(package, package_dir)
        return [m for m in found if keep is None or m[1] in keep]


if __name__ == "__main__":  # setuptools runs this file as __main__; tests import the table
    setup(cmdclass={"build_py": RobotBuildPy}, options={"egg_info": {"egg_base": str(HERE)}})
