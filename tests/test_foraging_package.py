"""The foraging-v0 package: its public names, its docs page and the spec's runnable example."""

from __future__ import annotations

import contextlib
import io
import pathlib
import re

import stigmax.scenarios.foraging as pkg
from stigmax.scenarios.foraging import env as F

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs" / "scenarios" / "foraging.md"


def test_public_names_are_the_same_objects_from_the_package_and_env() -> None:
    for name in F.__all__:
        assert getattr(pkg, name) is getattr(F, name), name
    # The item codes are read by the robot world (stigmax.robot.world) from the package.
    assert (pkg.ON_GROUND, pkg.CARRIED, pkg.DELIVERED, pkg.UNUSED) == (0, 1, 2, 3)


def test_docs_page_lists_every_feature_and_metric() -> None:
    page = DOCS.read_text(encoding="utf-8")
    for i, name in enumerate(F.OBS_FEATURES):
        assert re.search(rf"^\| {i} \| `{name}` \|", page, re.M), f"feature {i} missing"
    for metric in (
        "food_delivered",
        "pickups",
        "deliveries_per_pickup",
        "collisions",
        "coverage",
        "pheromone_mass",
        "alive_agents",
    ):
        assert f"`{metric}`" in page and metric in F.ForagingEnv.__doc__, metric
    assert "seeds/000" in page


def test_spec_example_runs() -> None:
    example = F.ForagingEnv.__doc__.split("Example::", 1)[1]
    code = "\n".join(line[8:] for line in example.splitlines() if line.strip())
    namespace: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "ForagingEnv example", "exec"), namespace)
    assert out.getvalue().split() == ["(8,)", "0.0"]
    assert namespace["obs"].shape == (8, 23)
    assert namespace["reward"].shape == (8,)
    assert float(namespace["info"]["metrics"]["food_delivered"]) == 0.0
