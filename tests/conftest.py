"""Test-wide setup: light XLA options and one persistent JAX compilation cache for every pytest
worker and what it starts; registration fixtures that undo themselves (and a check that no test
leaves a registration behind); and the tiny trained runs that tests needing *a* trained run share.

Registrations. The env registry (``stigmax.core.registry._REGISTRY``) and the policy registry
(``stigmax.core.policy._POLICIES``) are process-wide: an entry a test registers by hand stays for
every later test of the worker (``stigmax list``, ``list_envs()`` parametrisations, name clashes).
:func:`registered_env` and :func:`registered_policy` register for the duration of a ``with`` block
and restore the table afterwards; the fixtures wrap them: ``cue_env``, ``reach_env`` and
``relay_env`` (the toy envs of :mod:`toy_envs`), ``register_env`` and ``register_policy`` (any).

Shared runs. A training through the runner traces and compiles its chunk and its evaluator and
writes checkpoints: seconds on a 2-core CPU, every time. Tests that only need *a* trained run of an
algorithm read a session-scoped one (``mappo_cue_run``, ``ddpg_run``), trained once per worker on
first use; their tests carry the run's ``xdist_group`` mark, so ``--dist loadgroup`` keeps them on
one worker, which trains it once. The runs are read-only for tests: a test that resumes or writes
trains its own directory.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from stigmax.jaxcache import enable_compilation_cache

TESTS = Path(__file__).resolve().parent
if str(TESTS) not in sys.path:  # toy_envs, fast_jit: importable whatever the rootdir
    sys.path.insert(0, str(TESTS))

# Light XLA options for every program the tests compile, the package's own included: compiles are
# most of the suite's time on a CPU, and these cut them to about a third (fast_jit.LIGHT_OPTIONS).
# XLA reads XLA_FLAGS when JAX starts its backend, so this runs before anything computes; xdist
# workers and test subprocesses inherit it. STIGMAX_TEST_XLA=full keeps XLA's default options.
if os.environ.get("STIGMAX_TEST_XLA", "light") != "full":
    import fast_jit

    os.environ["XLA_FLAGS"] = fast_jit.with_light_flags(os.environ.get("XLA_FLAGS", ""))

# The tests' compilation cache, also for what they start: the CLI, Ray workers and subprocesses
# enable $STIGMAX_CACHE. Set it to use another directory (an empty one measures a cold start:
# ``STIGMAX_CACHE=$(mktemp -d) make test``).
enable_compilation_cache(os.environ.setdefault("STIGMAX_CACHE", str(TESTS.parent / ".jax_cache")))


# ------------------------------------------------------------------------------------ registries
@contextlib.contextmanager
def registered_env(
    env_id: str, entry_point: Callable[..., Any], description: str = ""
) -> Iterator[str]:
    """``env_id`` registered to ``entry_point`` inside the block; the registry as it was afterwards.

    The built-in scenarios are loaded first, so they are never what gets undone. An id already taken
    by another entry point raises (``register``'s own check), as it would for a user.
    """
    from stigmax.core import registry

    registry.load_scenarios()
    before = registry._REGISTRY.get(env_id)
    registry.register(env_id, entry_point, description)
    try:
        yield env_id
    finally:
        if before is None:
            registry._REGISTRY.pop(env_id, None)
        else:
            registry._REGISTRY[env_id] = before


@contextlib.contextmanager
def registered_policy(name: str, factory: Callable[..., Any]) -> Iterator[str]:
    """``name`` registered to ``factory`` inside the block; the policy table as it was afterwards."""
    from stigmax.core import policy

    policy.list_policies()  # every scenario's baselines first, so only this entry is undone
    before = policy._POLICIES.get(name)
    policy.register_policy(name, factory)
    try:
        yield name
    finally:
        if before is None:
            policy._POLICIES.pop(name, None)
        else:
            policy._POLICIES[name] = before


@pytest.fixture(autouse=True)
def _registries_are_left_as_found() -> Iterator[None]:
    """Fails a test that leaves an env id or a policy name registered (or replaced) behind it, and
    puts the tables back: registrations go through the fixtures below, or ``monkeypatch``."""
    from stigmax.core import policy, registry

    registry.load_scenarios()  # what discovery adds on first use is not the test's doing
    policy.list_policies()
    envs, policies = dict(registry._REGISTRY), dict(policy._POLICIES)
    yield
    changed = {
        "env ids": sorted(set(envs) ^ set(registry._REGISTRY)) or None,
        "policy names": sorted(set(policies) ^ set(policy._POLICIES)) or None,
    }
    changed = {k: v for k, v in changed.items() if v}
    if not changed and (envs != registry._REGISTRY or policies != policy._POLICIES):
        changed = {"entries": "replaced"}
    for table, before in ((registry._REGISTRY, envs), (policy._POLICIES, policies)):
        table.clear()  # put back, so one leak does not fail the tests after it
        table.update(before)
    assert not changed, (
        f"the test changed the registries: {changed}; register through the conftest fixtures "
        "(cue_env, reach_env, relay_env, register_env, register_policy), which undo it"
    )


def toy_env_spec(env_id: str) -> tuple[str, Callable[..., Any], str]:
    """``(env_id, entry point, description)`` of a toy env of :mod:`toy_envs`."""
    import toy_envs

    cls, description = {
        "cuetest-v0": (toy_envs.CueEnv, "trainer test task"),
        "reachtest-v0": (toy_envs.ReachEnv, "continuous trainer test task"),
        "relaytest-v0": (toy_envs.RelayEnv, "graph encoder test task"),
    }[env_id]
    return env_id, cls, description


@pytest.fixture
def register_env() -> Iterator[Callable[..., str]]:
    """``register_env(env_id, entry_point, description="") -> env_id``, undone after the test."""
    with contextlib.ExitStack() as stack:
        yield lambda *args: stack.enter_context(registered_env(*args))


@pytest.fixture
def register_policy() -> Iterator[Callable[[str, Callable[..., Any]], str]]:
    """``register_policy(name, factory) -> name``, undone after the test."""
    with contextlib.ExitStack() as stack:
        yield lambda name, factory: stack.enter_context(registered_policy(name, factory))


@pytest.fixture
def cue_env() -> Iterator[str]:
    """``"cuetest-v0"`` (:class:`toy_envs.CueEnv`) registered for the test."""
    with registered_env(*toy_env_spec("cuetest-v0")) as env_id:
        yield env_id


@pytest.fixture
def reach_env() -> Iterator[str]:
    """``"reachtest-v0"`` (:class:`toy_envs.ReachEnv`) registered for the test."""
    with registered_env(*toy_env_spec("reachtest-v0")) as env_id:
        yield env_id


@pytest.fixture
def relay_env() -> Iterator[str]:
    """``"relaytest-v0"`` (:class:`toy_envs.RelayEnv`) registered for the test."""
    with registered_env(*toy_env_spec("relaytest-v0")) as env_id:
        yield env_id


# ------------------------------------------------------------------------------------ shared runs
def _train_once(factory: pytest.TempPathFactory, name: str, config: dict[str, Any]) -> Path:
    from stigmax.training import train

    with registered_env(*toy_env_spec(config["env"])):
        return train(config, out=factory.mktemp(name) / "run")


@pytest.fixture(scope="session")
def mappo_cue_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished run of :func:`toy_envs.mappo_cue_config` (two phases, checkpoints at updates 2,
    4 and 6). Tests read it with ``cue_env`` registered; mark them ``xdist_group("mappo_cue_run")``."""
    from toy_envs import mappo_cue_config

    return _train_once(tmp_path_factory, "mappo_cue", mappo_cue_config())


@pytest.fixture(scope="session")
def ddpg_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished DDPG run with Ornstein-Uhlenbeck noise (:func:`toy_envs.offpolicy_config`,
    checkpoints at updates 3 and 6). Tests read it with ``reach_env`` registered; mark them
    ``xdist_group("ddpg_run")``."""
    from toy_envs import offpolicy_config

    return _train_once(tmp_path_factory, "ddpg", offpolicy_config("ddpg", noise="ou"))
