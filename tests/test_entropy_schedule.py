"""The entropy-coefficient schedule of MAPPO (issue 20: the foraging preset's collapse fix)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from fast_jit import fast_jit
from stigmax.algos.mappo import MAPPO, make_config
from toy_envs import CueEnv

TINY = dict(
    num_envs=2,
    rollout_len=4,
    chunk_len=4,
    epochs=1,
    hidden=8,
    layer_norm=False,
    total_env_steps=2 * 4 * 10,  # 10 updates
    shard=False,
)


def test_linear_schedule_moves_from_ent_coef_to_final_then_holds():
    cfg = make_config(
        {
            **TINY,
            "ent_coef": 0.05,
            "ent_schedule": "linear",
            "ent_coef_final": 0.01,
            "ent_anneal_fraction": 0.5,
        }
    )
    trainer = MAPPO(CueEnv(num_agents=2, max_steps=4), cfg)
    got = [float(trainer.ent_coef_at(jnp.int32(u))) for u in (0, 1, 5, 9)]
    np.testing.assert_allclose(got, [0.05, 0.042, 0.01, 0.01], rtol=1e-6)
    constant = MAPPO(CueEnv(num_agents=2, max_steps=4), make_config({**TINY, "ent_coef": 0.05}))
    assert constant.ent_coef_at(jnp.int32(7)) == 0.05
    at_once = make_config(
        {**TINY, "ent_schedule": "linear", "ent_coef_final": 0.02, "ent_anneal_fraction": 0.0}
    )
    assert float(MAPPO(CueEnv(), at_once).ent_coef_at(jnp.int32(0))) == pytest.approx(0.02)


def test_the_scheduled_coefficient_is_the_one_the_loss_uses():
    """Updates log the coefficient they used, and a schedule that starts at the constant's value
    gives that constant's first update exactly (same loss, same gradients)."""
    env = CueEnv(num_agents=2, max_steps=4)
    sched = MAPPO(
        env, make_config({**TINY, "ent_coef": 0.3, "ent_schedule": "linear", "ent_coef_final": 0.0})
    )
    const = MAPPO(env, make_config({**TINY, "ent_coef": 0.3}))
    ts = fast_jit(sched.init)(jax.random.PRNGKey(0))
    _, m_s = fast_jit(sched.run, static_argnums=1)(ts, 3)
    _, m_c = fast_jit(const.run, static_argnums=1)(ts, 1)
    np.testing.assert_allclose(np.asarray(m_s["ent_coef"]), [0.3, 0.27, 0.24], rtol=1e-5)
    np.testing.assert_allclose(
        float(m_s["policy_loss"][0]), float(m_c["policy_loss"][0]), rtol=1e-5
    )
    with pytest.raises(ValueError, match="ent_schedule"):
        make_config({"ent_schedule": "cosine"})
