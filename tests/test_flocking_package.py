"""The flocking-v0 package: its public names, its docs page and the spec's runnable example."""

from __future__ import annotations

import contextlib
import io
import pathlib

import stigmax.scenarios.flocking as pkg
from stigmax.scenarios.flocking import env as F

DOCS = pathlib.Path(__file__).resolve().parents[1] / "docs" / "scenarios" / "flocking.md"


def test_public_names_are_the_same_objects_from_the_package_and_env() -> None:
    for name in F.__all__:
        assert getattr(pkg, name) is getattr(F, name), name


def test_docs_page_names_every_feature_block_term_and_metric() -> None:
    page = DOCS.read_text(encoding="utf-8")
    for name in ("vel_x", "vel_y", "prev_sensed", "current_sensed", "total_sensed", "swarm_size"):
        assert f"`{name}`" in page and name in F.FlockingEnv.__doc__, name
    for term in F.REWARD_TERMS:
        assert f"`reward_{term}`" in page or f"**{term.replace('_', ' ')}**" in page, term
    for metric in ("order", "cohesion", "min_separation", "leader_error", "fragmentation"):
        assert f"`{metric}`" in page and metric in F.FlockingEnv.__doc__, metric
    assert "seeds/003" in page


def test_spec_example_runs() -> None:
    example = F.FlockingEnv.__doc__.split("Example::", 1)[1]
    code = "\n".join(line[8:] for line in example.splitlines() if line.strip())
    namespace: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(code, "FlockingEnv example", "exec"), namespace)
    assert out.getvalue().split() == ["(6,)", "(6,)"]
    assert namespace["obs"].shape == (6, F.NUM_OBS + 3 + 5 * 6)
