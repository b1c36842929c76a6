"""Discovery of scenarios and algorithms: built-in folders, entry points of installed packages, and
the errors a broken or incomplete one gives."""

from __future__ import annotations

import sys
import textwrap
from pathlib import Path

import pytest

from stigmax.algos import base as algos_base
from stigmax.core import policy as core_policy
from stigmax.core import registry

SCENARIO_DIR = Path(registry.__file__).resolve().parents[1] / "scenarios"


def _fake_distribution(
    root: Path, name: str, group: str, entry: str, module: str, code: str
) -> None:
    """What pip leaves in site-packages for a package with one entry point: a module and a
    ``*.dist-info`` folder with ``METADATA`` and ``entry_points.txt``."""
    (root / f"{module}.py").write_text(textwrap.dedent(code))
    info = root / f"{name}-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text(f"Metadata-Version: 2.1\nName: {name}\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text(f"[{group}]\n{entry} = {module}\n")


@pytest.fixture
def fresh_discovery(monkeypatch):
    """Discovery runs again from scratch; the tables are restored afterwards."""
    registry.load_scenarios()
    algos_base.load_algorithms()
    monkeypatch.setattr(registry, "_REGISTRY", dict(registry._REGISTRY))
    monkeypatch.setattr(registry, "_loaded", False)
    monkeypatch.setattr(core_policy, "_POLICIES", dict(core_policy._POLICIES))
    monkeypatch.setattr(algos_base, "_ALGORITHMS", dict(algos_base._ALGORITHMS))
    monkeypatch.setattr(algos_base, "_loaded", False)
    return monkeypatch


def test_every_builtin_scenario_folder_is_discovered():
    folders = {p.name for p in SCENARIO_DIR.iterdir() if (p / "__init__.py").is_file()}
    assert folders == {"foraging", "flocking", "search_track", "boxes", "urban", "mpe"}
    registry.load_scenarios()
    for folder in folders:
        assert f"stigmax.scenarios.{folder}" in sys.modules
    assert {
        "foraging-v0",
        "flocking-v0",
        "search-track-v0",
        "boxes-v0",
        "urban-v0",
        "mpe-simple-spread-v0",
    } <= set(registry.list_envs())
    # Each scenario's baselines register with the scenarios, not with a hard-coded list.
    assert {"rules", "boids", "search_sweep", "boxes_fsm", "urban_bdi", "mpe_assigned"} <= set(
        core_policy.list_policies()
    )


def test_an_installed_entry_point_registers_its_scenario(tmp_path, fresh_discovery):
    _fake_distribution(
        tmp_path,
        "toy_plugin",
        registry.ENTRY_POINT_GROUP,
        "toy",
        "toy_plugin_scenario",
        """
        from stigmax.core import registry
        from stigmax.core.policy import RandomPolicy, register_policy

        def make(**kw):
            return registry.make("foraging-v0", **kw)

        registry.register("toyplugin-v0", make, "a plugin's scenario")
        register_policy("toyplugin_random", RandomPolicy)
        """,
    )
    fresh_discovery.syspath_prepend(str(tmp_path))
    assert "toyplugin-v0" in registry.list_envs()
    assert registry.spec("toyplugin-v0").description == "a plugin's scenario"
    assert "toyplugin_random" in core_policy.list_policies()


def test_a_broken_entry_point_fails_loudly_naming_it(tmp_path, fresh_discovery):
    _fake_distribution(
        tmp_path,
        "broken_plugin",
        registry.ENTRY_POINT_GROUP,
        "broken",
        "broken_plugin_scenario",
        "raise RuntimeError('missing dependency xyz')\n",
    )
    fresh_discovery.syspath_prepend(str(tmp_path))
    with pytest.raises(ImportError, match=r"'broken'.*broken_plugin_scenario.*missing dependency"):
        registry.list_envs()
    # Not marked loaded: the next call raises again instead of serving a partial table.
    with pytest.raises(ImportError, match="broken"):
        registry.make("foraging-v0")


def test_unknown_algorithm_lists_the_registered_ones():
    with pytest.raises(ValueError, match=r"'algorithm' = 'ppo2'.*ddpg, mappo, sac"):
        algos_base.get_algorithm("ppo2")
    assert {"mappo", "sac", "ddpg"} <= set(algos_base.list_algorithms())


def test_an_installed_algorithm_registers_and_is_checked_against_the_protocol(
    tmp_path, fresh_discovery
):
    _fake_distribution(
        tmp_path,
        "algo_plugin",
        algos_base.ENTRY_POINT_GROUP,
        "half",
        "algo_plugin_module",
        """
        from stigmax.algos.base import register_algorithm

        class HalfTrainer:
            def __init__(self, env, config, phase):
                self.actor = None

        register_algorithm("half", HalfTrainer, lambda overrides: dict(overrides))
        """,
    )
    fresh_discovery.syspath_prepend(str(tmp_path))
    algo = algos_base.get_algorithm("half")
    with pytest.raises(TypeError, match=r"'half'.*HalfTrainer lacks CARRIED_FIELDS.*init, run"):
        algos_base.build_trainer(algo, None, {}, None)


def test_registration_refuses_a_taken_name(fresh_discovery):
    with pytest.raises(ValueError, match="already registered"):
        core_policy.register_policy("random", lambda env: None)
    with pytest.raises(ValueError, match="already registered"):
        algos_base.register_algorithm("mappo", object, dict)
    with pytest.raises(ValueError, match="lower-case identifier"):
        algos_base.register_algorithm("My-Algo", object, dict)
