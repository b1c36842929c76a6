"""Validated configuration (stigmax.core.params) and the scenario registry (stigmax.core.registry)."""

from __future__ import annotations

import dataclasses
import importlib
import pathlib
import re

import pytest

import stigmax
from stigmax.core import params as P
from stigmax.core import registry

SCENARIO_DIR = pathlib.Path(registry.__file__).resolve().parents[1] / "scenarios"


def make(**overrides):
    return stigmax.make("foraging-v0", **overrides)


# ----------------------------------------------------------------------------- unknown keys
@pytest.mark.parametrize(
    ("key", "close"),
    [("num_agent", "num_agents"), ("evaporaton", "evaporation"), ("gridsize", "grid_size")],
)
def test_unknown_key_names_key_and_suggests_close_one(key, close):
    with pytest.raises(ValueError) as err:
        make(**{key: 4})
    msg = str(err.value)
    assert f"'{key}'" in msg
    assert "unknown key" in msg
    assert f"Did you mean '{close}'" in msg or f"'{close}'" in msg.split("Allowed")[0]
    assert "foraging-v0" in msg
    # The full list of allowed keys, config and params alike, follows.
    allowed = msg.split("Allowed keys:")[1]
    for name in ("num_agents", "grid_size", "evaporation", "max_steps"):
        assert name in allowed


def test_unknown_key_without_close_match_has_no_hint():
    with pytest.raises(ValueError, match="unknown key 'zzzzzz'") as err:
        make(zzzzzz=1)
    assert "Did you mean" not in str(err.value)


# ----------------------------------------------------------------------------- ranges and types
@pytest.mark.parametrize(
    ("overrides", "field", "value", "allowed"),
    [
        ({"evaporation": 2.0}, "evaporation", "2.0", "0.0 <= value <= 1.0"),
        ({"evaporation": -0.1}, "evaporation", "-0.1", "0.0 <= value <= 1.0"),
        ({"num_agents": 0}, "num_agents", "0", "1 <= value <= 4096"),
        ({"num_agents": 5000}, "num_agents", "5000", "1 <= value <= 4096"),
        ({"diffusion": 0.3}, "diffusion", "0.3", "0.0 <= value <= 0.25"),
        ({"max_steps": 0}, "max_steps", "0", "1 <= value <= 1000000"),
        ({"neighbour_method": "x"}, "neighbour_method", "'x'", "one of 'auto', 'allpairs', 'grid'"),
    ],
)
def test_out_of_range_names_field_value_and_range(overrides, field, value, allowed):
    with pytest.raises(ValueError) as err:
        make(**overrides)
    msg = str(err.value)
    assert f"'{field}' = {value}" in msg
    assert "out of range" in msg
    assert f"allowed: {allowed}" in msg


@pytest.mark.parametrize(
    ("overrides", "pattern"),
    [
        ({"num_agents": 2.5}, r"'num_agents' must be an integer, got 2\.5"),
        ({"num_agents": "many"}, r"'num_agents' must be an integer"),
        ({"num_agents": True}, r"'num_agents' must be an integer"),
        ({"num_agents": None}, r"'num_agents' must be an integer"),
        ({"pheromone_enabled": "maybe"}, r"'pheromone_enabled' must be a boolean, got 'maybe'"),
        ({"pheromone_enabled": 2}, r"'pheromone_enabled' must be a boolean"),
        ({"evaporation": "fast"}, r"'evaporation' must be a number"),
        ({"evaporation": True}, r"'evaporation' must be a number"),
        ({"evaporation": float("nan")}, r"'evaporation' must be finite"),
        ({"evaporation": float("inf")}, r"'evaporation' must be finite"),
        ({"neighbour_method": 3}, r"'neighbour_method' must be a string"),
    ],
)
def test_type_errors_raise(overrides, pattern):
    with pytest.raises(ValueError, match=pattern):
        make(**overrides)


def test_values_are_coerced_to_the_field_type():
    env = make(num_agents="8", max_steps=12.0, pheromone_enabled="false", shaping=0, speed=1)
    assert env.config.num_agents == 8 and type(env.config.num_agents) is int
    assert env.default_params.max_steps == 12 and type(env.default_params.max_steps) is int
    assert env.default_params.pheromone_enabled is False
    assert env.default_params.shaping is False
    assert env.default_params.speed == 1.0 and type(env.default_params.speed) is float
    assert make(pheromone_enabled="Yes").default_params.pheromone_enabled is True


@pytest.mark.parametrize(
    ("overrides", "field", "limit"),
    [
        ({"num_agents": 4, "num_active_agents": 5}, "num_active_agents", "num_agents (4)"),
        (
            {"num_food_sources": 2, "num_active_sources": 3},
            "num_active_sources",
            "num_food_sources",
        ),
        (
            {"max_circle_obstacles": 1, "num_circle_obstacles": 2},
            "num_circle_obstacles",
            "max_circle_obstacles",
        ),
        (
            {"max_rect_obstacles": 0, "num_rect_obstacles": 1},
            "num_rect_obstacles",
            "max_rect_obstacles",
        ),
    ],
)
def test_cross_field_checks(overrides, field, limit):
    with pytest.raises(ValueError) as err:
        make(**overrides)
    msg = str(err.value)
    assert f"'{field}'" in msg and limit in msg
    # At the limit it is fine.
    ok = dict(overrides)
    ok[field] = ok[field] - 1
    make(**ok)


# ----------------------------------------------------------------------------- registry
def test_unknown_env_id_lists_registered_ids():
    with pytest.raises(ValueError) as err:
        stigmax.make("forage-v0")
    msg = str(err.value)
    assert "'forage-v0'" in msg
    for env_id in stigmax.list_envs():
        assert env_id in msg


def test_list_envs():
    ids = stigmax.list_envs()
    assert "foraging-v0" in ids
    assert ids == sorted(ids) and len(ids) == len(set(ids))
    assert all(re.fullmatch(r"[a-z][a-z0-9_-]*-v\d+", i) for i in ids)
    assert registry.spec("foraging-v0").description


def test_every_scenario_package_registers_an_id():
    """A scenario folder the registry does not discover, or that registers nothing, fails."""
    packages = sorted(
        f"stigmax.scenarios.{p.name}"
        for p in SCENARIO_DIR.iterdir()
        if p.is_dir() and (p / "__init__.py").is_file()
    )
    assert "stigmax.scenarios.foraging" in packages
    ids = stigmax.list_envs()
    for package in packages:
        importlib.import_module(package)
        owned = [
            i
            for i in ids
            if getattr(registry.spec(i).entry_point, "__module__", "").startswith(package + ".")
        ]
        assert owned, f"{package} registers no env id"
    # And nothing the package registers comes from outside a discovered scenario folder. (Test
    # modules register toy envs, e.g. cuetest-v0 from tests/toy_envs.py, in whichever worker ran
    # them first: those are not the package's.)
    for env_id in ids:
        module = registry.spec(env_id).entry_point.__module__
        if module.startswith("stigmax."):
            assert module.rsplit(".", 1)[0] in packages, env_id


def test_register_validates_ids(monkeypatch):
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))

    def entry(**kw):
        return stigmax.make("foraging-v0", **kw)

    for bad in ("Foraging-v0", "foraging", "foraging-v", "9lives-v0", "foo bar-v1"):
        with pytest.raises(ValueError, match="must look like"):
            stigmax.register(bad, entry)
    stigmax.register("testonly-v0", entry, "a test id")
    stigmax.register("testonly-v0", entry)  # same entry point again: fine
    assert "testonly-v0" in stigmax.list_envs()
    with pytest.raises(ValueError, match="already registered"):
        stigmax.register("testonly-v0", lambda **kw: None)
    with pytest.raises(ValueError, match="already registered"):
        stigmax.register("foraging-v0", entry)
    env = stigmax.make("testonly-v0", num_agents=3)
    assert env.num_agents == 3


# ----------------------------------------------------------------------------- overrides land
def test_overrides_land_in_config_or_params():
    env = make(num_agents=6, grid_size=16, neighbour_method="grid", evaporation=0.3, max_steps=40)
    assert env.config.num_agents == 6 and env.num_agents == 6
    assert env.config.grid_size == 16 and env.config.neighbour_method == "grid"
    assert env.default_params.evaporation == 0.3 and env.default_params.max_steps == 40
    config_fields = set(P.field_names(env.config))
    param_fields = set(P.field_names(env.default_params))
    assert not config_fields & param_fields  # every key has exactly one home
    assert {"num_agents", "grid_size"} <= config_fields
    assert {"evaporation", "max_steps", "agent_loss"} <= param_fields
    # Everything not overridden keeps its default.
    default = make()
    for name in config_fields - {"num_agents", "grid_size", "neighbour_method"}:
        assert getattr(env.config, name) == getattr(default.config, name)
    for name in param_fields - {"evaporation", "max_steps"}:
        assert getattr(env.default_params, name) == getattr(default.default_params, name)


def test_replace_params_validates():
    env = make(num_agents=4, evaporation=0.2)
    before = env.default_params
    new = env.replace_params(evaporation=0.5, max_steps="7")
    assert new.evaporation == 0.5 and new.max_steps == 7
    assert env.default_params is before and before.evaporation == 0.2  # not mutated
    assert new.num_active_agents == before.num_active_agents
    # Starting from given params.
    newer = env.replace_params(new, agent_loss=0.5)
    assert newer.agent_loss == 0.5 and newer.evaporation == 0.5
    with pytest.raises(ValueError, match=r"'evaporation' = 2\.0 is out of range"):
        env.replace_params(evaporation=2.0)
    with pytest.raises(ValueError, match="'num_active_agents' = 5"):
        env.replace_params(num_active_agents=5)  # cross-field against config.num_agents = 4
    with pytest.raises(ValueError, match=r"unknown key 'evaporaton'.*Did you mean 'evaporation'"):
        env.replace_params(evaporaton=0.1)
    with pytest.raises(ValueError, match="unknown key 'num_agents'"):
        env.replace_params(num_agents=8)  # a config field: needs a new env
    with pytest.raises(ValueError, match="must be a boolean"):
        env.replace_params(shaping="perhaps")


def test_describe_lists_every_field_with_range_and_doc():
    env = make()
    for obj in (env.config, env.default_params):
        rows = P.describe(obj)
        assert [r[0] for r in rows] == P.field_names(obj)
        for name, default, allowed, doc in rows:
            assert doc, f"{name} has no doc"
            assert allowed
            assert default == getattr(type(obj)(), name)
    rows = {r[0]: r for r in P.describe(env.default_params)}
    assert rows["evaporation"][2] == "0.0 <= value <= 1.0"
    assert rows["reward_pickup"][2] == "any value of the field's type"
    assert {r[0]: r for r in P.describe(env.config)}["neighbour_method"][2].startswith("one of")


def test_apply_and_validate_on_a_small_dataclass():
    @dataclasses.dataclass(frozen=True)
    class Cfg:
        n: int = P.param(3, lo=1, doc="count")
        x: float = P.param(0.5, hi=1.0, doc="share")
        mode: str = P.param("a", choices=("a", "b"), doc="mode")
        free: float = 2.0  # no metadata: never validated

    out = P.apply(Cfg(), {"n": 5, "x": -3.0, "mode": "b"}, "owner")
    assert (out.n, out.x, out.mode) == (5, -3.0, "b")
    with pytest.raises(ValueError, match=r"owner: 'n' = 0 is out of range; allowed: value >= 1"):
        P.apply(Cfg(), {"n": 0}, "owner")
    with pytest.raises(ValueError, match=r"'x' = 1\.5 is out of range; allowed: value <= 1\.0"):
        P.apply(Cfg(), {"x": 1.5}, "owner")
    with pytest.raises(ValueError, match="'mode' = 'c'"):
        P.apply(Cfg(), {"mode": "c"}, "owner")
    with pytest.raises(ValueError, match=r"unknown key 'nn'.*Did you mean 'n'"):
        P.apply(Cfg(), {"nn": 1}, "owner")
    assert P.apply(Cfg(), {"free": -100.0}, "owner").free == -100.0
