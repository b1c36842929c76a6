"""Recurrent MAPPO (and IPPO) with a centralized critic: one jittable ``train(key)`` per configuration.

One shared actor acts on each agent's local observation (MLP or graph/conv encoder → GRU → head); a
separate critic reads the env's agent-specific global state (``critic="local"``: IPPO). ``E`` envs ×
``N`` agents are flattened env-major to ``B = E·N`` sequences, cut into chunks for recurrent BPTT.
Layout, action heads and sharding are described in ``docs/training.md``.

# Important: which done does what.
# * The hidden state is reset by the *previous* step's ``info["episode_done"]``: ``resets[t]`` is True
#   when ``obs[t]`` is an episode's first observation.
# * GAE's ``dones[t]`` is the step's own per-agent ``terminated``; ``truncated[t]`` cuts the recursion
#   but bootstraps from ``V(final_global_state[t])`` (the state before the auto-reset).
# * Losses count an entry only if the agent was alive *before* the step.
# Box actions are clipped on the way to the env only: the rollout stores the unclipped Gaussian sample,
# so the PPO ratio is an exact density ratio of what was sampled.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from stigmax.algos import curriculum as cur
from stigmax.algos.base import register_algorithm
from stigmax.algos.mappo_config import MAPPOConfig, make_config
from stigmax.algos.mappo_networks import (
    _is_graph,
    action_dim,
    action_nvec,
    default_networks,
    swarm_minibatch_indices,
)
from stigmax.algos.ppo_core import (
    LossInfo,
    RunningMoments,
    ValueNormalizer,
    chunk_sequences,
    chunk_start_carries,
    gae,
    make_optimizer,
    masked_mean,
    next_values_from,
    normalize_advantages,
    ppo_losses,
)
from stigmax.core.env import MultiAgentEnv, next_global_state
from stigmax.core.spaces import Box
from stigmax.nets import (
    DiagGaussian,
)
from stigmax.policies.learned import env_actions

Array = jax.Array
PyTree = Any


# ------------------------------------------------------------------------------------------ state
@struct.dataclass
class RunnerState:
    """Everything with a leading environment (or env × agent) axis: what sharding splits."""

    env_state: Any  # batched env state, leaves (E, ...)
    obs: Array  # (E, N, F)
    critic_in: Array  # (E, N, G) the critic's input for `obs`: global state, or obs for IPPO
    last_done: Array  # (E,) bool: the previous step ended the episode (resets the hidden state)
    actor_carry: Array  # (E * N, Ha)
    critic_carry: Array  # (E * N, Hc)
    ep_return: Array  # (E,) float32 return so far of the running episode


@struct.dataclass
class TrainState:
    """The whole training state: checkpointing it and restoring it resumes training exactly."""

    actor_params: PyTree
    critic_params: PyTree
    actor_opt: PyTree
    critic_opt: PyTree
    value_stats: RunningMoments
    runner: RunnerState
    curriculum: cur.CurriculumState
    key: Array  # (2,) uint32
    update: Array  # () int32 updates done
    env_steps: Array  # () int32 environment steps done (summed over environments)


@struct.dataclass
class Transition:
    """One rollout step of every (env, agent) pair, flattened to ``B = E * N``."""

    obs: Array  # (B, F)
    critic_in: Array  # (B, G)
    action: Array  # (B, K) int32, or (B, D) float32: the unclipped Gaussian sample (see the top)
    log_prob: Array  # (B,)
    value: Array  # (B,) critic output (normalised scale when value_norm)
    reward: Array  # (B,)
    terminated: Array  # (B,)
    truncated: Array  # (B,) time limit and not terminated
    final_value: Array  # (B,) raw-scale V(state before auto-reset), used where truncated
    alive: Array  # (B,) alive before the step
    reset: Array  # (B,) this step's obs starts an episode
    actor_h: Array  # (B, Ha) carry passed into the actor's step
    critic_h: Array  # (B, Hc) carry passed into the critic's step


UPDATE_METRICS = (
    "policy_loss",
    "value_loss",
    "entropy",
    "approx_kl",
    "reverse_kl",
    "clip_fraction",
    "grad_norm_actor",
    "grad_norm_critic",
    "value_mean",
    "advantage_std",
    "ent_coef",
    "explained_variance",
    "reward_mean",
    "alive_share",
    "episodes",
    "stage",
    "promoted",
)
"""The metrics of every update (plus ``episode/<metric>`` means, ``action_std`` for Box actions and
``action_share/<k>_<v>`` for (Multi)Discrete ones: the share of alive agent-steps whose sub-action
``k`` took value ``v``)."""


# ------------------------------------------------------------------------------------------ diagnostics
def explained_variance(values: Array, returns: Array, mask: Array) -> Array:
    """``1 - Var(returns - values) / Var(returns)`` over ``mask``-True entries (raw scale).

    1 is a perfect critic, 0 one no better than the mean return, negative a harmful one. A constant
    return (zero variance) gives 0.
    """
    mu = masked_mean(returns, mask)
    var_r = masked_mean(jnp.square(returns - mu), mask)
    err = returns - values
    var_e = masked_mean(jnp.square(err - masked_mean(err, mask)), mask)
    return jnp.where(var_r > 1e-12, 1.0 - var_e / jnp.maximum(var_r, 1e-12), 0.0)


def action_shares(nvec: tuple[int, ...], action: Array, mask: Array) -> dict[str, Array]:
    """``{"action_share/<k>_<v>": share}``: how often sub-action ``k`` took value ``v``.

    ``action`` is ``(T, B, K)`` (or ``(T, B)`` for one sub-action); shares are over ``mask``-True
    agent-steps. A policy collapsing onto one action (e.g. turning in place) shows here first.
    """
    a = action.reshape((*mask.shape, -1))
    out = {}
    for k, n in enumerate(nvec):
        for v in range(n):
            out[f"action_share/{k}_{v}"] = masked_mean((a[..., k] == v).astype(jnp.float32), mask)
    return out


# ------------------------------------------------------------------------------------------ trainer
class MAPPO:
    """A recurrent MAPPO/IPPO trainer for one env, config, curriculum and pair of networks.

    ``init(key)`` builds a :class:`TrainState`; ``update(state)`` runs one rollout and one PPO update;
    ``run(state, n)`` runs ``n`` updates in one ``lax.scan``; :func:`make_train` wraps them into the
    single pure ``train(key)``. All are jittable and ``vmap`` over seeds.
    """

    CARRIED_FIELDS = ("actor_params", "critic_params", "actor_opt", "critic_opt", "value_stats")
    """The :class:`TrainState` fields a curriculum phase switch keeps (``stigmax.training.transfer``)."""

    def __init__(
        self,
        env: MultiAgentEnv,
        config: MAPPOConfig | None = None,
        curriculum: cur.Curriculum | None = None,
        actor: nn.Module | None = None,
        critic: nn.Module | None = None,
    ):
        self.env = env
        self.config = config = config or MAPPOConfig()
        default_actor, default_critic = default_networks(env, config)
        self.actor = actor if actor is not None else default_actor
        self.critic = critic if critic is not None else default_critic
        self.num_agents = env.num_agents
        # The head's actions are (..., K) or (..., D); env_actions maps them to the space's own shape
        # (a Discrete scalar, a Box's shape, clipped to its bounds).
        self.action_space = env.action_space()
        self.continuous = isinstance(self.action_space, Box)
        self.action_nvec = () if self.continuous else action_nvec(env)
        self.batch = config.num_envs * env.num_agents
        self.steps_per_update = config.num_envs * config.rollout_len
        self.num_updates = max(1, config.total_env_steps // self.steps_per_update)
        if (self.batch * (config.rollout_len // config.chunk_len)) % config.num_minibatches:
            raise ValueError(
                f"mappo: 'num_minibatches' = {config.num_minibatches} must divide the "
                f"{self.batch * (config.rollout_len // config.chunk_len)} training chunks "
                f"(num_envs x agents x rollout_len / chunk_len)"
            )
        # A graph encoder mixes the rows of one swarm: minibatches then hold whole (chunk, env) swarms.
        self.swarm_group = env.num_agents if _is_graph(self.actor) or _is_graph(self.critic) else 1
        num_groups = config.num_envs * (config.rollout_len // config.chunk_len)
        if self.swarm_group > 1 and num_groups % config.num_minibatches:
            raise ValueError(
                f"mappo: 'num_minibatches' = {config.num_minibatches} must divide the {num_groups} "
                f"swarm chunks (num_envs x rollout_len / chunk_len): encoder 'gcn' keeps each "
                f"(chunk, env) swarm of {env.num_agents} agents in one minibatch"
            )
        self.curriculum = curriculum or cur.Curriculum.single()
        if len(cur.split_phases(self.curriculum)) > 1:
            raise ValueError(
                "this curriculum changes env_config or num_envs between stages (several phases); "
                "one trainer runs one phase: train it with stigmax.training.train, which switches "
                "phases, or give each phase its own MAPPO"
            )
        probe_metrics = self._metric_names()
        self.metric_names = probe_metrics
        self.tables = cur.compile_curriculum(self.curriculum, env, probe_metrics)
        self.normalizer = ValueNormalizer(decay=config.value_norm_decay)
        self.actor_tx = make_optimizer(
            self._schedule(config.actor_lr), config.max_grad_norm, config.adam_eps
        )
        self.critic_tx = make_optimizer(
            self._schedule(config.critic_lr), config.max_grad_norm, config.adam_eps
        )
        self.mesh = None
        if config.shard and len(jax.devices()) > 1:
            devices = jax.devices()
            if config.num_envs % len(devices):
                raise ValueError(
                    f"mappo: 'num_envs' = {config.num_envs} must be a multiple of the "
                    f"{len(devices)} local devices to shard (or set shard=false)"
                )
            self.mesh = Mesh(np.asarray(devices), ("envs",))

    # ---------------------------------------------------------------- helpers
    def _schedule(self, lr: float) -> optax.ScalarOrSchedule:
        if not self.config.anneal_lr:
            return lr
        steps = self.num_updates * self.config.epochs * self.config.num_minibatches
        return optax.linear_schedule(lr, 0.0, max(steps, 1))

    def ent_coef_at(self, update: Array) -> Array | float:
        """The entropy coefficient of update ``update`` (0-based) under ``ent_schedule``."""
        cfg = self.config
        if cfg.ent_schedule == "constant":
            return cfg.ent_coef
        span = cfg.ent_anneal_fraction * self.num_updates
        if span <= 0:
            return jnp.float32(cfg.ent_coef_final)
        frac = jnp.clip(update.astype(jnp.float32) / span, 0.0, 1.0)
        return cfg.ent_coef + (cfg.ent_coef_final - cfg.ent_coef) * frac

    def _metric_names(self) -> tuple[str, ...]:
        key = jax.random.PRNGKey(0)
        _obs, state = jax.eval_shape(self.env.reset, key)
        actions = jax.eval_shape(lambda: self.env.action_space().sample(key, self.num_agents))
        info = jax.eval_shape(self.env.step, key, state, actions)[5]
        return (*sorted(info["metrics"]), cur.RETURN_METRIC)

    def _critic_input(self, obs: Array, env_state: Any, params: Any) -> Array:
        if self.config.critic == "local":
            return obs
        return jax.vmap(self.env.global_state, in_axes=(0, None))(env_state, params)

    def _flat(self, x: Array) -> Array:
        return x.reshape((self.batch, *x.shape[2:]))

    def _constrain(self, runner: RunnerState) -> RunnerState:
        """Pins the env axis of every runner leaf to the device mesh (no-op on one device)."""
        if self.mesh is None:
            return runner
        sharding = NamedSharding(self.mesh, PartitionSpec("envs"))
        return jax.tree_util.tree_map(
            lambda x: jax.lax.with_sharding_constraint(x, sharding), runner
        )

    def stage_params(self, stage: Array) -> Any:
        """The env params of a curriculum stage (traced)."""
        return self.tables.stage_params(stage)

    # ---------------------------------------------------------------- init
    def _fresh_runner(self, key: Array, params: Any) -> RunnerState:
        e = self.config.num_envs
        obs, env_state = self.env.reset_batch(jax.random.split(key, e), params)
        runner = RunnerState(
            env_state=env_state,
            obs=obs,
            critic_in=self._critic_input(obs, env_state, params),
            last_done=jnp.ones((e,), bool),
            actor_carry=self.actor.initialize_carry(self.batch),
            critic_carry=self.critic.initialize_carry(self.batch),
            ep_return=jnp.zeros((e,), jnp.float32),
        )
        return self._constrain(runner)

    def init(self, key: Array) -> TrainState:
        """A fresh train state: initialised networks and optimisers, reset environments, stage 0."""
        k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
        params = self.stage_params(jnp.zeros((), jnp.int32))
        runner = self._fresh_runner(k_env, params)
        obs = self._flat(runner.obs)[None]
        resets = jnp.ones((1, self.batch), bool)
        actor_params = self.actor.init(k_actor, runner.actor_carry, obs, resets)
        critic_in = self._flat(runner.critic_in)[None]
        critic_params = self.critic.init(k_critic, runner.critic_carry, critic_in, resets)
        return TrainState(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt=self.actor_tx.init(actor_params),
            critic_opt=self.critic_tx.init(critic_params),
            value_stats=self.normalizer.init(),
            runner=runner,
            curriculum=cur.init_curriculum_state(self.tables),
            key=k_next,
            update=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
        )

    # ---------------------------------------------------------------- rollout
    def _raw_value(self, stats: RunningMoments, v: Array) -> Array:
        return self.normalizer.denormalize(stats, v) if self.config.value_norm else v

    def _rollout(
        self, ts: TrainState, key: Array, params: Any
    ) -> tuple[RunnerState, Transition, Array, dict[str, Array]]:
        cfg, e, n = self.config, self.config.num_envs, self.num_agents

        def step(carry: tuple, key_t: Array) -> tuple[tuple, tuple]:
            runner = carry
            k_act, k_env = jax.random.split(key_t)
            reset = jnp.repeat(runner.last_done, n)  # (B,)
            obs = self._flat(runner.obs)
            critic_in = self._flat(runner.critic_in)
            alive = self._flat(jax.vmap(self.env.alive_of)(runner.env_state))
            actor_carry, dist = self.actor.apply(
                ts.actor_params, runner.actor_carry, obs, reset, method="step"
            )
            action = dist.sample(k_act)
            log_prob = dist.log_prob(action)
            critic_carry, value = self.critic.apply(
                ts.critic_params, runner.critic_carry, critic_in, reset, method="step"
            )
            # Box: the env gets the sample clipped to the bounds; `action` stays unclipped (see the top).
            to_env = env_actions(self.action_space, action.reshape((e, n, *action.shape[1:])))
            next_obs, env_state, reward, terminated, truncated, info = self.env.step_batch(
                jax.random.split(k_env, e), runner.env_state, to_env, params
            )
            trunc = truncated & ~terminated

            def final_values() -> Array:
                final_in = (
                    info["final_observation"]
                    if cfg.critic == "local"
                    else info["final_global_state"]
                )
                no_reset = jnp.zeros((self.batch,), bool)
                _, v = self.critic.apply(
                    ts.critic_params, critic_carry, self._flat(final_in), no_reset, method="step"
                )
                return self._raw_value(ts.value_stats, v)

            final_value = jax.lax.cond(
                jnp.any(trunc), final_values, lambda: jnp.zeros((self.batch,), jnp.float32)
            )
            done = info["episode_done"]  # (E,)
            if cfg.critic == "local":
                next_critic_in = next_obs
            else:
                next_critic_in = next_global_state(
                    done,
                    info["final_global_state"],
                    lambda: self._critic_input(next_obs, env_state, params),
                )
            ep_return = runner.ep_return + jnp.sum(reward, axis=1)
            record = cur.episode_records(self.metric_names, info["metrics"], ep_return)
            transition = Transition(
                obs=obs,
                critic_in=critic_in,
                action=action,
                log_prob=log_prob,
                value=value,
                reward=self._flat(reward),
                terminated=self._flat(terminated),
                truncated=self._flat(trunc),
                final_value=final_value,
                alive=alive,
                reset=reset,
                actor_h=runner.actor_carry,
                critic_h=runner.critic_carry,
            )
            runner = RunnerState(
                env_state=env_state,
                obs=next_obs,
                critic_in=next_critic_in,
                last_done=done,
                actor_carry=actor_carry,
                critic_carry=critic_carry,
                ep_return=jnp.where(done, 0.0, ep_return),
            )
            return self._constrain(runner), (transition, record, done)

        runner, (traj, records, dones) = jax.lax.scan(
            step, ts.runner, jax.random.split(key, cfg.rollout_len)
        )
        # Bootstrap after the last step: the critic's value of the next observation, carry carried on.
        reset = jnp.repeat(runner.last_done, n)
        _, last_value = self.critic.apply(
            ts.critic_params,
            runner.critic_carry,
            self._flat(runner.critic_in),
            reset,
            method="step",
        )
        episodes = {"records": records, "dones": dones}  # (T, E, M), (T, E)
        return runner, traj, self._raw_value(ts.value_stats, last_value), episodes

    # ---------------------------------------------------------------- update
    def _advantages(
        self, traj: Transition, last_value: Array, stats: RunningMoments
    ) -> tuple[Array, Array]:
        values = self._raw_value(stats, traj.value)
        next_values = next_values_from(values, last_value)
        next_values = jnp.where(traj.truncated, traj.final_value, next_values)
        return gae(
            traj.reward,
            values,
            next_values,
            traj.terminated,
            self.config.gamma,
            self.config.gae_lambda,
            truncated=traj.truncated,
        )

    def _loss(
        self,
        actor_params: PyTree,
        critic_params: PyTree,
        batch: dict[str, Array],
        stats: RunningMoments,
        ent_coef: Array | float | None = None,
    ) -> tuple[Array, LossInfo]:
        cfg = self.config
        _, dist = self.actor.apply(actor_params, batch["actor_h0"], batch["obs"], batch["reset"])
        _, values = self.critic.apply(
            critic_params, batch["critic_h0"], batch["critic_in"], batch["reset"]
        )
        targets = batch["returns"]
        if cfg.value_norm:
            targets = self.normalizer.normalize(stats, targets)
        return ppo_losses(
            dist.log_prob(batch["action"]),
            batch["log_prob"],
            batch["advantages"],
            values,
            batch["value"],
            targets,
            dist.entropy(),
            batch["alive"],
            clip_eps=cfg.clip_eps,
            value_clip=cfg.value_clip,
            huber_delta=cfg.huber_delta,
            ent_coef=cfg.ent_coef if ent_coef is None else ent_coef,
            vf_coef=cfg.vf_coef,
            kl_coef=cfg.kl_coef,
        )

    def _learn(
        self, ts: TrainState, traj: Transition, last_value: Array, key: Array
    ) -> tuple[tuple, dict[str, Array]]:
        """The PPO part of an update: advantages, value-norm, ``epochs`` x minibatches of steps.

        Returns ``((actor_params, critic_params, actor_opt, critic_opt, value_stats), metrics)``
        with the learning metrics (losses, KLs, grad norms, value and advantage statistics).
        """
        cfg = self.config
        advantages, returns = self._advantages(traj, last_value, ts.value_stats)
        stats = ts.value_stats
        if cfg.value_norm:
            stats = self.normalizer.update(stats, returns, traj.alive)
        norm_adv = normalize_advantages(advantages, traj.alive)

        data = {
            "obs": traj.obs,
            "critic_in": traj.critic_in,
            "action": traj.action,
            "log_prob": traj.log_prob,
            "value": traj.value,
            "alive": traj.alive,
            "reset": traj.reset,
            "advantages": norm_adv,
            "returns": returns,
        }
        chunks = chunk_sequences(data, cfg.chunk_len)  # leaves (L, C*B, ...)
        chunks["actor_h0"] = chunk_start_carries(traj.actor_h, cfg.chunk_len)  # (C*B, H)
        chunks["critic_h0"] = chunk_start_carries(traj.critic_h, cfg.chunk_len)
        num_chunks = chunks["actor_h0"].shape[0]
        mb_size = num_chunks // cfg.num_minibatches
        grad_fn = jax.value_and_grad(self._loss, argnums=(0, 1), has_aux=True)
        # A constant coefficient stays a compile-time constant (the same program as before schedules).
        ent_coef = None if cfg.ent_schedule == "constant" else self.ent_coef_at(ts.update)

        def minibatch(carry: tuple, idx: Array) -> tuple[tuple, tuple]:
            actor_params, critic_params, actor_opt, critic_opt = carry
            batch = {
                k: (jnp.take(v, idx, axis=0) if k.endswith("_h0") else jnp.take(v, idx, axis=1))
                for k, v in chunks.items()
            }
            (_, info), (g_actor, g_critic) = grad_fn(
                actor_params, critic_params, batch, stats, ent_coef
            )
            up_a, actor_opt = self.actor_tx.update(g_actor, actor_opt, actor_params)
            up_c, critic_opt = self.critic_tx.update(g_critic, critic_opt, critic_params)
            actor_params = optax.apply_updates(actor_params, up_a)
            critic_params = optax.apply_updates(critic_params, up_c)
            norms = (optax.tree.norm(g_actor), optax.tree.norm(g_critic))
            return (actor_params, critic_params, actor_opt, critic_opt), (info, norms)

        def epoch(carry: tuple, key_e: Array) -> tuple[tuple, tuple]:
            if self.swarm_group > 1:
                idx = swarm_minibatch_indices(
                    key_e, num_chunks, self.swarm_group, cfg.num_minibatches
                )
            else:
                perm = jax.random.permutation(key_e, num_chunks)
                idx = perm.reshape((cfg.num_minibatches, mb_size))
            return jax.lax.scan(minibatch, carry, idx)

        carry0 = (ts.actor_params, ts.critic_params, ts.actor_opt, ts.critic_opt)
        (actor_params, critic_params, actor_opt, critic_opt), (infos, norms) = jax.lax.scan(
            epoch, carry0, jax.random.split(key, cfg.epochs)
        )
        metrics = {
            "policy_loss": jnp.mean(infos.policy_loss),
            "value_loss": jnp.mean(infos.value_loss),
            "entropy": jnp.mean(infos.entropy),
            "approx_kl": jnp.mean(infos.approx_kl),
            "reverse_kl": jnp.mean(infos.reverse_kl),
            "clip_fraction": jnp.mean(infos.clip_fraction),
            "grad_norm_actor": jnp.mean(norms[0]),
            "grad_norm_critic": jnp.mean(norms[1]),
            "value_mean": masked_mean(self._raw_value(stats, traj.value), traj.alive),
            "advantage_std": jnp.sqrt(
                masked_mean(
                    jnp.square(advantages - masked_mean(advantages, traj.alive)), traj.alive
                )
            ),
            "ent_coef": jnp.asarray(cfg.ent_coef if ent_coef is None else ent_coef, jnp.float32),
            "explained_variance": explained_variance(
                self._raw_value(ts.value_stats, traj.value), returns, traj.alive
            ),
        }
        return (actor_params, critic_params, actor_opt, critic_opt, stats), metrics

    def update(self, ts: TrainState) -> tuple[TrainState, dict[str, Array]]:
        """One rollout of ``rollout_len`` steps in every env, then ``epochs`` PPO epochs on it."""
        key, k_roll, k_train, k_reset = jax.random.split(ts.key, 4)
        params = self.stage_params(ts.curriculum.stage)
        runner, traj, last_value, episodes = self._rollout(ts, k_roll, params)
        learned, metrics = self._learn(ts, traj, last_value, k_train)
        actor_params, critic_params, actor_opt, critic_opt, stats = learned

        # Curriculum bookkeeping: finished episodes of this rollout enter the window, in time order.
        cstate = ts.curriculum
        records = episodes["records"].reshape((-1, len(self.metric_names)))
        dones = episodes["dones"].reshape(-1)
        cstate, promote = cur.step_curriculum(
            cstate, self.tables, records, dones, self.steps_per_update
        )
        # On promotion every env restarts under the new stage's params.
        runner = jax.lax.cond(
            promote,
            lambda: self._fresh_runner(k_reset, self.stage_params(cstate.stage)),
            lambda: runner,
        )
        n_done = jnp.sum(dones)
        episode_means = cur.episode_means(self.metric_names, records, dones)
        metrics = {
            **metrics,
            "reward_mean": masked_mean(traj.reward, traj.alive),
            "alive_share": jnp.mean(traj.alive.astype(jnp.float32)),
            "episodes": n_done.astype(jnp.float32),
            "stage": cstate.stage.astype(jnp.float32),
            "promoted": promote.astype(jnp.float32),
            **episode_means,
        }
        if not self.continuous:
            metrics.update(action_shares(self.action_nvec, traj.action, traj.alive))
        if self.continuous:
            # The Gaussian's std after the update (state-independent for the default head, so one
            # step on the rollout's first observations shows it): how much the policy still explores.
            _, dist = self.actor.apply(
                actor_params, traj.actor_h[0], traj.obs[0], traj.reset[0], method="step"
            )
            if isinstance(dist, DiagGaussian):
                metrics["action_std"] = jnp.mean(dist.std)
        new_ts = TrainState(
            actor_params=actor_params,
            critic_params=critic_params,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            value_stats=stats,
            runner=runner,
            curriculum=cstate,
            key=key,
            update=ts.update + 1,
            env_steps=ts.env_steps + self.steps_per_update,
        )
        return new_ts, metrics

    def run(self, ts: TrainState, num_updates: int) -> tuple[TrainState, dict[str, Array]]:
        """``num_updates`` updates in one ``lax.scan``; metrics stacked ``(num_updates,)``."""
        return jax.lax.scan(lambda s, _: self.update(s), ts, None, length=num_updates)


def make_train(
    config: MAPPOConfig | Mapping[str, Any] | None = None,
    env: MultiAgentEnv | None = None,
    curriculum: cur.Curriculum | None = None,
    actor: nn.Module | None = None,
    critic: nn.Module | None = None,
) -> Callable[[Array], tuple[TrainState, dict[str, Array]]]:
    """``train(key) -> (final TrainState, per-update metrics)``: pure, jittable, ``vmap`` s over seeds.

    Args:
        config: a :class:`MAPPOConfig` or its overrides.
        env: the environment (default: ``foraging-v0`` with default settings).
        curriculum: stages of env params (default: one stage, the env's params).
        actor: actor network (default: :func:`default_networks`).
        critic: critic network.
    """
    if not isinstance(config, MAPPOConfig):
        config = make_config(config)
    if env is None:
        from stigmax.core.registry import make

        env = make("foraging-v0")
    trainer = MAPPO(env, config, curriculum, actor, critic)

    def train(key: Array) -> tuple[TrainState, dict[str, Array]]:
        return trainer.run(trainer.init(key), trainer.num_updates)

    train.trainer = trainer  # type: ignore[attr-defined]
    return train


register_algorithm(
    "mappo", MAPPO, make_config, "recurrent MAPPO / IPPO (critic: global or local), PPO family"
)

__all__ = [
    "MAPPO",
    "UPDATE_METRICS",
    "MAPPOConfig",
    "RunnerState",
    "TrainState",
    "Transition",
    "action_dim",
    "action_nvec",
    "action_shares",
    "default_networks",
    "explained_variance",
    "make_config",
    "make_train",
    "swarm_minibatch_indices",
]
