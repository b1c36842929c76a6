"""What the off-policy trainers (:mod:`stigmax.algos.sac`, :mod:`stigmax.algos.ddpg`) share.

* :class:`OffPolicyConfig`: the hyper-parameters every one of them has (envs, budget, replay, update
  ratio, discount, Polyak rate, optimisers, networks, critic input), validated by
  :func:`make_offpolicy_config` through :mod:`stigmax.core.params`;
* the networks' pieces: :class:`QNetwork`, :class:`TwinQ` (``num_qs`` critics; DDPG uses one),
  :func:`box_bounds`;
* :func:`polyak` target averaging and the JAX :class:`ReplayBuffer`;
* :class:`OffPolicyTrainer`: the multi-agent collection and update loop. One *update* steps every env
  once (actions from :meth:`OffPolicyTrainer.explore`, uniform over the Box before
  ``learning_starts``), stores the ``E·N`` rows (final observations, terminations only, alive masks:
  see :mod:`stigmax.algos.sac`), runs ``updates_per_step`` gradient steps of the subclass's
  ``learn_step`` on uniform batches and does the curriculum bookkeeping, all under ``jit``/``lax.scan``;
  subclasses give the learner (``init_learner``, ``learn_step``, ``LEARNER_FIELDS``,
  ``LEARN_METRICS``, ``state_cls``) and the exploration;
* :func:`learned_policy` and :func:`make_train_fn`: the module-level ``*_policy`` and ``make_train``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from stigmax.algos import curriculum as cur
from stigmax.algos.ppo_core import masked_mean
from stigmax.core import params as P
from stigmax.core.env import MultiAgentEnv, next_global_state
from stigmax.core.spaces import Box
from stigmax.nets.core import MLP, VALUE_GAIN, kernel_initializer

Array = jax.Array
PyTree = Any


# ------------------------------------------------------------------------------------------ config
@dataclasses.dataclass(frozen=True)
class OffPolicyConfig:
    """The fields every off-policy trainer's config has; subclasses redeclare a field to change its
    default (SAC's are the flocking document's, DDPG's the common DDPG/TD3 ones)."""

    num_envs: int = P.param(16, lo=1, hi=1 << 16, doc="Parallel environments.")
    total_env_steps: int = P.param(
        1_000_000, lo=1, hi=1 << 40, doc="Environment steps to train (summed over environments)."
    )
    buffer_size: int = P.param(
        100_000,
        lo=1,
        hi=1 << 30,
        doc="Replay capacity in agent transitions (rows); the oldest rows are overwritten.",
    )
    batch_size: int = P.param(256, lo=1, hi=1 << 20, doc="Rows per gradient step.")
    learning_starts: int = P.param(
        5_000,
        lo=0,
        hi=2**31 - 1,
        doc="Env steps (summed over envs) of uniform random actions before the first gradient step.",
    )
    agent_steps_per_update: float = P.param(
        10.0,
        lo=1e-3,
        hi=1e9,
        doc="Agent transitions collected per gradient step (ML-Agents' steps_per_update); sets "
        "updates_per_step = round(num_envs x agents / this), at least 1, when that is 0.",
    )
    updates_per_step: int = P.param(
        0,
        lo=0,
        hi=100_000,
        doc="Gradient steps per step of all envs; 0 = derived from agent_steps_per_update.",
    )
    gamma: float = P.param(0.99, lo=0.0, hi=1.0, doc="Discount.")
    tau: float = P.param(0.005, lo=0.0, hi=1.0, doc="Polyak rate of the target networks.")
    target_update_every: int = P.param(
        1, lo=1, hi=100_000, doc="Gradient steps between Polyak updates."
    )
    actor_lr: float = P.param(3e-4, lo=0.0, hi=1.0, doc="Actor Adam learning rate.")
    critic_lr: float = P.param(3e-4, lo=0.0, hi=1.0, doc="Critic Adam learning rate.")
    adam_eps: float = P.param(1e-8, lo=0.0, hi=1.0, doc="Adam epsilon.")
    max_grad_norm: float = P.param(
        0.0, lo=0.0, hi=1e6, doc="Global gradient-norm clip per network; 0 = none."
    )
    hidden: str = P.param(
        "256,128,64", doc="Hidden widths of actor and critic MLPs, comma-separated (or a list)."
    )
    activation: str = P.param(
        "relu", choices=("relu", "tanh", "elu", "gelu"), doc="MLP activation."
    )
    layer_norm: bool = P.param(False, doc="LayerNorm on the input and after each hidden layer.")
    kernel_init: str = P.param(
        "uniform",
        choices=("uniform", "orthogonal"),
        doc="uniform = U(+-1/sqrt(fan_in)), PyTorch's Linear default that SB3 and CleanRL use; "
        "orthogonal = the MAPPO networks' init (stigmax.nets.core: ReLU gain, heads 0.01 and 1).",
    )
    critic_input: str = P.param(
        "local",
        choices=("local", "global"),
        doc="local = Q(obs, action); global = Q(global state, obs, action) (centralised critic).",
    )

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """``hidden`` as a tuple of widths."""
        return P.parse_widths(self.hidden, "config")


def make_offpolicy_config(default: Any, overrides: Mapping[str, Any] | None, owner: str) -> Any:
    """``default`` (an :class:`OffPolicyConfig` subclass instance) with ``overrides`` applied and
    validated: unknown keys and bad values raise naming ``owner`` and the field; ``hidden`` may be a
    list; ``batch_size`` must fit in ``buffer_size``."""
    overrides = dict(overrides or {})
    if isinstance(overrides.get("hidden"), (list, tuple)):
        overrides["hidden"] = ",".join(str(h) for h in overrides["hidden"])
    cfg = P.apply(default, overrides, owner)
    hidden = P.parse_widths(cfg.hidden, owner)
    cfg = dataclasses.replace(cfg, hidden=",".join(str(h) for h in hidden))
    if cfg.batch_size > cfg.buffer_size:
        raise ValueError(
            f"{owner}: 'batch_size' = {cfg.batch_size} must not exceed 'buffer_size' = "
            f"{cfg.buffer_size}"
        )
    return cfg


def network_kwargs(config: OffPolicyConfig) -> dict[str, Any]:
    """The MLP settings actor and critic share."""
    return dict(
        hidden=config.hidden_sizes,
        activation=config.activation,
        layer_norm=config.layer_norm,
        kernel_init=config.kernel_init,
    )


# ------------------------------------------------------------------------------------------ networks
def mlp_torso(
    hidden: Sequence[int], activation: str, layer_norm: bool, kernel_init: str
) -> nn.Module:
    """The actors' and critics' MLP (input LayerNorm with ``layer_norm``)."""
    return MLP(
        tuple(hidden),
        activation,
        layer_norm=layer_norm,
        input_norm=layer_norm,
        kernel_init=kernel_init,
    )


class FeedForwardActor(nn.Module):
    """The :class:`stigmax.nets.Actor` call convention for a memoryless actor that defines
    ``dist(obs)``, so :class:`stigmax.policies.learned.LearnedPolicy` and the trainers' policy
    wrappers run it: an empty ``(B, 0)`` carry, ``step(carry, obs (B, F), reset (B,)) -> (carry,
    dist)``."""

    def dist(self, obs: Array) -> Any:
        raise NotImplementedError

    def __call__(self, carry: Array, obs: Array, resets: Array) -> tuple[Array, Any]:
        """Sequence form ``(carry, obs (T, B, F), resets) -> (carry, dist (T, B))``; no memory."""
        return carry, self.dist(obs)

    def step(self, carry: Array, obs: Array, reset: Array) -> tuple[Array, Any]:
        """``carry (B, 0), obs (B, F), reset (B,) -> (carry, dist (B,))``."""
        return carry, self.dist(obs)

    def initialize_carry(self, batch: int) -> Array:
        """The empty ``(batch, 0)`` carry of a feed-forward actor."""
        return jnp.zeros((batch, 0), jnp.float32)


class QNetwork(nn.Module):
    """One Q-function: MLP on the concatenated input → linear head: ``(..., D) -> (...)``."""

    hidden: Sequence[int] = (256, 128, 64)
    activation: str = "relu"
    layer_norm: bool = False
    kernel_init: str = "uniform"

    @nn.compact
    def __call__(self, x: Array) -> Array:
        h = mlp_torso(self.hidden, self.activation, self.layer_norm, self.kernel_init)(x)
        q = nn.Dense(
            1,
            kernel_init=kernel_initializer(self.kernel_init, VALUE_GAIN),
            bias_init=nn.initializers.zeros,
        )(h)
        return q[..., 0]


class TwinQ(nn.Module):
    """``num_qs`` independently initialised :class:`QNetwork` s: ``(inputs (..., D), action (..., A))
    -> (num_qs, ...)``.

    Written as separate submodules (``q_0``, ``q_1``, ...) rather than ``nn.vmap`` over one: the lifted
    init compiled about 3x slower on CPU, and at these widths the two matmuls cost the same as one
    batched one.
    """

    hidden: Sequence[int] = (256, 128, 64)
    activation: str = "relu"
    layer_norm: bool = False
    kernel_init: str = "uniform"
    num_qs: int = 2

    @nn.compact
    def __call__(self, inputs: Array, action: Array) -> Array:
        x = jnp.concatenate([inputs, action], axis=-1)
        return jnp.stack(
            [
                QNetwork(
                    tuple(self.hidden),
                    self.activation,
                    self.layer_norm,
                    self.kernel_init,
                    name=f"q_{i}",
                )(x)
                for i in range(self.num_qs)
            ]
        )


def box_bounds(
    env: MultiAgentEnv, owner: str = "SAC"
) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """The finite ``(low, high)`` of a 1-D Box action space, as tuples.

    Raises:
        ValueError: for a non-Box space, a Box that is not 1-D, or one with infinite or empty bounds.
    """
    space = env.action_space()
    if not isinstance(space, Box) or len(space.shape) != 1:
        raise ValueError(
            f"{owner} needs a 1-D Box action space; {env.env_id} has {space!r} (use MAPPO for "
            f"Discrete and MultiDiscrete actions)"
        )
    low = np.broadcast_to(np.asarray(space.low, np.float32), space.shape)
    high = np.broadcast_to(np.asarray(space.high, np.float32), space.shape)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
        raise ValueError(
            f"{owner} squashes actions into the Box, so its bounds must be finite with high > low; "
            f"{env.env_id} has low={low.tolist()}, high={high.tolist()}"
        )
    return tuple(float(x) for x in low), tuple(float(x) for x in high)


def polyak(online: PyTree, target: PyTree, tau: float | Array) -> PyTree:
    """``tau · online + (1 − tau) · target``, leaf by leaf (``tau = 1`` copies ``online``)."""
    return jax.tree_util.tree_map(lambda o, t: tau * o + (1.0 - tau) * t, online, target)


def adam(lr: float, config: OffPolicyConfig) -> optax.GradientTransformation:
    """Adam with the config's epsilon, after a global-norm clip when ``max_grad_norm > 0``."""
    tx = optax.adam(lr, eps=config.adam_eps)
    if config.max_grad_norm > 0:
        tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), tx)
    return tx


def apply_grads(
    tx: optax.GradientTransformation, grads: PyTree, opt_state: PyTree, params: PyTree
) -> tuple[PyTree, PyTree]:
    """One optimiser step: ``(new params, new optimiser state)``."""
    updates, opt_state = tx.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


# ------------------------------------------------------------------------------------------ replay
@struct.dataclass
class ReplayBuffer:
    """A fixed-capacity ring buffer of transitions, as one pytree (checkpointable, jittable).

    ``data`` maps field names to arrays ``(capacity, ...)``. :meth:`add` writes a batch of rows at
    ``ptr`` (wrapping around, overwriting the oldest rows once full); :meth:`sample` draws rows
    uniformly, with replacement, among the ``size`` filled ones.
    """

    data: dict[str, Array]
    ptr: Array  # () int32 next row to write
    size: Array  # () int32 rows filled, at most capacity

    @classmethod
    def create(cls, capacity: int, example: Mapping[str, Any]) -> ReplayBuffer:
        """An empty buffer whose rows have the shapes and dtypes of ``example`` (one row, no batch)."""
        data = {
            k: jnp.zeros((capacity, *jnp.shape(v)), jnp.asarray(v).dtype)
            for k, v in example.items()
        }
        return cls(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))

    @property
    def capacity(self) -> int:
        return int(next(iter(self.data.values())).shape[0])

    def add(self, rows: Mapping[str, Array]) -> ReplayBuffer:
        """Writes ``rows`` (every leaf ``(n, ...)``, ``n <= capacity``) after the newest row."""
        n = int(next(iter(rows.values())).shape[0])
        cap = self.capacity
        if n > cap:
            raise ValueError(
                f"replay buffer: one insert of {n} rows exceeds the capacity {cap}; raise "
                f"'buffer_size' to at least num_envs x num_agents"
            )
        idx = (self.ptr + jnp.arange(n, dtype=jnp.int32)) % cap
        data = {k: v.at[idx].set(jnp.asarray(rows[k], v.dtype)) for k, v in self.data.items()}
        return self.replace(
            data=data, ptr=(self.ptr + n) % cap, size=jnp.minimum(self.size + n, cap)
        )

    def sample(self, key: Array, batch_size: int) -> dict[str, Array]:
        """``batch_size`` rows drawn uniformly among the filled ones (row 0 while empty)."""
        idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.size, 1))
        return {k: jnp.take(v, idx, axis=0) for k, v in self.data.items()}


# ------------------------------------------------------------------------------------------ state
@struct.dataclass
class RunnerState:
    """The environments between steps."""

    env_state: Any  # batched env state, leaves (E, ...)
    obs: Array  # (E, N, F)
    # (E, N, G) global state of `obs` for a global critic; None for a local one (orbax cannot save the
    # zero-size arrays an empty placeholder would be).
    state: Array | None
    ep_return: Array  # (E,) float32 return so far of the running episode
    # (E·N, A) exploration-noise state of a trainer with temporally correlated noise (DDPG's
    # Ornstein-Uhlenbeck process); None otherwise.
    noise: Array | None = None


# ------------------------------------------------------------------------------------------ trainer
class OffPolicyTrainer:
    """The multi-agent off-policy loop for one env, config, curriculum and pair of networks.

    ``init(key)`` builds the subclass's ``state_cls`` (its learner fields, the replay buffer, the
    runner, the curriculum position, counters); ``update(state)`` steps every env once, stores the
    transitions and runs the gradient steps; ``run(state, n)`` runs ``n`` updates in one ``lax.scan``
    (``train`` is the same). All jittable. The attributes the training runner reads
    (``steps_per_update``, ``num_updates``, ``num_agents``, ``tables``, ``stage_params``, ``actor``,
    ``metric_names``) mean what they mean on :class:`stigmax.algos.mappo.MAPPO`.

    A subclass sets ``NAME`` (error prefix), ``CARRIED_FIELDS`` (what a curriculum phase switch keeps:
    ``stigmax.training.transfer``), ``LEARNER_FIELDS`` (the state fields a gradient step
    reads and writes, ``grad_steps`` last), ``LEARN_METRICS``, ``state_cls`` and implements
    ``default_networks``, ``init_learner``, ``learn_step`` and ``explore``.
    """

    NAME = "off-policy"
    LEARNER_FIELDS: tuple[str, ...] = ()
    CARRIED_FIELDS: tuple[str, ...] = ()
    LEARN_METRICS: tuple[str, ...] = ()
    state_cls: type = object

    def __init__(
        self,
        env: MultiAgentEnv,
        config: OffPolicyConfig,
        curriculum: cur.Curriculum | None = None,
        actor: nn.Module | None = None,
        critic: nn.Module | None = None,
    ):
        self.env = env
        self.config = config
        default_actor, default_critic = self.default_networks(env, config)
        self.actor = actor if actor is not None else default_actor
        self.critic = critic if critic is not None else default_critic
        self.num_agents = env.num_agents
        self.low, self.high = box_bounds(env, self.NAME.upper())
        self.action_dim = len(self.low)
        self.batch = config.num_envs * env.num_agents
        if self.batch > config.buffer_size:
            raise ValueError(
                f"{self.NAME}: 'buffer_size' = {config.buffer_size} must hold one step of every "
                f"env: at least num_envs x agents = {self.batch}"
            )
        self.updates_per_step = config.updates_per_step or max(
            1, round(self.batch / config.agent_steps_per_update)
        )
        self.steps_per_update = config.num_envs  # env steps per update, as MAPPO counts them
        self.num_updates = max(1, config.total_env_steps // self.steps_per_update)
        self.curriculum = curriculum or cur.Curriculum.single()
        if len(cur.split_phases(self.curriculum)) > 1:
            raise ValueError(
                "this curriculum changes env_config or num_envs between stages (several phases); "
                f"one trainer runs one phase: give each phase its own {self.NAME.upper()}"
            )
        self.metric_names = self._metric_names()
        self.tables = cur.compile_curriculum(self.curriculum, env, self.metric_names)
        self.actor_tx = adam(config.actor_lr, config)
        self.critic_tx = adam(config.critic_lr, config)

    # ---------------------------------------------------------------- subclass hooks
    def default_networks(self, env: MultiAgentEnv, config: Any) -> tuple[nn.Module, nn.Module]:
        raise NotImplementedError

    def init_learner(
        self, k_actor: Array, k_critic: Array, obs: Array, inputs: Array, action: Array
    ) -> dict[str, Any]:
        """The learner fields but ``grad_steps``, from example actor and critic inputs."""
        raise NotImplementedError

    def learn_step(
        self, learner: Mapping[str, Any], batch: Mapping[str, Array], key: Array
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        raise NotImplementedError

    def explore(
        self, actor_params: PyTree, obs: Array, noise: Array | None, key: Array
    ) -> tuple[Array, Array | None]:
        """Collection actions ``(B, A)`` for ``obs`` ``(B, F)`` and the next noise state."""
        raise NotImplementedError

    def initial_noise(self) -> Array | None:
        """The exploration-noise state of fresh environments (None: stateless exploration)."""
        return None

    def idle_metrics(self, learner: Mapping[str, Any]) -> dict[str, Array]:
        """The :attr:`LEARN_METRICS` of an update without gradient steps (zeros)."""
        return {k: jnp.zeros((), jnp.float32) for k in self.LEARN_METRICS}

    # ---------------------------------------------------------------- helpers
    def _metric_names(self) -> tuple[str, ...]:
        key = jax.random.PRNGKey(0)
        _obs, state = jax.eval_shape(self.env.reset, key)
        actions = jax.eval_shape(lambda: self.env.action_space().sample(key, self.num_agents))
        info = jax.eval_shape(self.env.step, key, state, actions)[5]
        return (*sorted(info["metrics"]), cur.RETURN_METRIC)

    def stage_params(self, stage: Array) -> Any:
        """The env params of a curriculum stage (traced)."""
        return self.tables.stage_params(stage)

    def _global(self) -> bool:
        return self.config.critic_input == "global"

    def _state_of(self, obs: Array, env_state: Any, params: Any) -> Array | None:
        """The critic's extra input for ``obs`` ``(E, N, F)``: the global state, or None."""
        if not self._global():
            return None
        return jax.vmap(self.env.global_state, in_axes=(0, None))(env_state, params)

    def _flat(self, x: Array) -> Array:
        return x.reshape((self.batch, *x.shape[2:]))

    def critic_inputs(self, obs: Array, state: Array | None) -> Array:
        """What the critics read besides the action: ``obs``, or ``state ⊕ obs`` (global critic)."""
        return jnp.concatenate([state, obs], axis=-1) if self._global() else obs

    def target_tau(self, grad_steps: Array) -> Array:
        """The Polyak rate after gradient step ``grad_steps``: ``tau`` every ``target_update_every``
        steps, 0 between."""
        return jnp.where(grad_steps % self.config.target_update_every == 0, self.config.tau, 0.0)

    def policy(self, actor_params: PyTree, deterministic: bool = True) -> Any:
        """The trained actor as a :class:`stigmax.core.policy.Policy` (greedy by default), for
        :func:`stigmax.evaluation.rollout.evaluate`, rendering and export."""
        from stigmax.policies.learned import LearnedPolicy

        return LearnedPolicy(self.env, self.actor, actor_params, deterministic)

    # ---------------------------------------------------------------- init
    def _fresh_runner(self, key: Array, params: Any) -> RunnerState:
        e = self.config.num_envs
        obs, env_state = self.env.reset_batch(jax.random.split(key, e), params)
        return RunnerState(
            env_state=env_state,
            obs=obs,
            state=self._state_of(obs, env_state, params),
            ep_return=jnp.zeros((e,), jnp.float32),
            noise=self.initial_noise(),
        )

    def init(self, key: Array) -> Any:
        """A fresh state: initialised networks (targets = online), optimisers, empty buffer, stage 0."""
        k_actor, k_critic, k_env, k_next = jax.random.split(key, 4)
        params = self.stage_params(jnp.zeros((), jnp.int32))
        runner = self._fresh_runner(k_env, params)
        obs = self._flat(runner.obs)
        state = self._flat(runner.state) if self._global() else None
        action = jnp.zeros((self.batch, self.action_dim), jnp.float32)
        learner = self.init_learner(k_actor, k_critic, obs, self.critic_inputs(obs, state), action)
        example = {
            "obs": obs[0],
            "action": action[0],
            "reward": jnp.zeros((), jnp.float32),
            "next_obs": obs[0],
            "done": jnp.zeros((), jnp.float32),
            "mask": jnp.zeros((), bool),
        }
        if self._global():
            example.update(state=state[0], next_state=state[0])
        return self.state_cls(
            **learner,
            buffer=ReplayBuffer.create(self.config.buffer_size, example),
            runner=runner,
            curriculum=cur.init_curriculum_state(self.tables),
            key=k_next,
            update=jnp.zeros((), jnp.int32),
            env_steps=jnp.zeros((), jnp.int32),
            grad_steps=jnp.zeros((), jnp.int32),
        )

    # ---------------------------------------------------------------- losses
    def critic_loss(
        self, critic_params: PyTree, batch: Mapping[str, Array], target: Array
    ) -> tuple[Array, Array]:
        """``½ Σ_j mean_mask (Q_j(s, a) − y)²`` and the critics' mean Q over masked rows."""
        inputs = self.critic_inputs(batch["obs"], batch.get("state"))
        q = self.critic.apply(critic_params, inputs, batch["action"])  # (num_qs, batch)
        mask = batch["mask"]
        loss = 0.5 * jnp.sum(jax.vmap(lambda qj: masked_mean(jnp.square(qj - target), mask))(q))
        return loss, masked_mean(jnp.mean(q, axis=0), mask)

    def critic_step(
        self, learner: dict[str, Any], batch: Mapping[str, Array], target: Array
    ) -> tuple[Array, Array, PyTree]:
        """One Adam step of the critics toward ``target``, in place on ``learner``; returns the
        loss, the mean Q and the gradient (for the metrics). Both learners run it before their
        actor step, which then reads the updated critics."""
        (loss, q_mean), grads = jax.value_and_grad(self.critic_loss, has_aux=True)(
            learner["critic_params"], batch, target
        )
        learner["critic_params"], learner["critic_opt"] = apply_grads(
            self.critic_tx, grads, learner["critic_opt"], learner["critic_params"]
        )
        return loss, q_mean, grads

    def _learn(
        self, learner: dict[str, Any], buffer: ReplayBuffer, key: Array
    ) -> tuple[dict[str, Any], dict[str, Array]]:
        """``updates_per_step`` gradient steps, each on a fresh uniform batch; mean metrics."""

        def body(learner: dict[str, Any], k: Array) -> tuple[dict[str, Any], dict[str, Array]]:
            k_sample, k_step = jax.random.split(k)
            batch = buffer.sample(k_sample, self.config.batch_size)
            return self.learn_step(learner, batch, k_step)

        learner, infos = jax.lax.scan(body, learner, jax.random.split(key, self.updates_per_step))
        return learner, jax.tree_util.tree_map(jnp.mean, infos)

    # ---------------------------------------------------------------- update
    def _env_step(
        self, ts: Any, key: Array, params: Any
    ) -> tuple[RunnerState, dict[str, Array], Array, Array]:
        """Steps every env once: the runner after it, the ``B`` replay rows, episode records, dones."""
        cfg, e, n = self.config, self.config.num_envs, self.num_agents
        runner = ts.runner
        k_act, k_rand, k_env = jax.random.split(key, 3)
        obs = self._flat(runner.obs)
        alive = self._flat(jax.vmap(self.env.alive_of)(runner.env_state))
        explored, noise = self.explore(ts.actor_params, obs, runner.noise, k_act)
        random_action = self.env.action_space().sample(k_rand, self.batch)
        action = jnp.where(ts.env_steps < cfg.learning_starts, random_action, explored)
        next_obs, env_state, reward, terminated, _truncated, info = self.env.step_batch(
            jax.random.split(k_env, e), runner.env_state, action.reshape((e, n, -1)), params
        )
        rows = {
            "obs": obs,
            "action": action,
            "reward": self._flat(reward),
            # The observation before any auto-reset: the true next observation of an episode's last step.
            "next_obs": self._flat(info["final_observation"]),
            # Terminations only: a truncated (time-limit) step bootstraps from its final observation.
            "done": self._flat(terminated).astype(jnp.float32),
            "mask": alive,
        }
        done = info["episode_done"]  # (E,)
        next_state = runner.state
        if self._global():
            rows["state"] = self._flat(runner.state)
            rows["next_state"] = self._flat(info["final_global_state"])
            next_state = next_global_state(
                done,
                info["final_global_state"],
                lambda: self._state_of(next_obs, env_state, params),
            )
        if noise is not None:  # a new episode starts its noise process afresh
            noise = jnp.where(jnp.repeat(done, n)[:, None], 0.0, noise)
        ep_return = runner.ep_return + jnp.sum(reward, axis=1)
        records = cur.episode_records(self.metric_names, info["metrics"], ep_return)
        runner = RunnerState(
            env_state=env_state,
            obs=next_obs,
            state=next_state,
            ep_return=jnp.where(done, 0.0, ep_return),
            noise=noise,
        )
        return runner, rows, records, done

    def update(self, ts: Any) -> tuple[Any, dict[str, Array]]:
        """One step of every env, its transitions stored, then ``updates_per_step`` gradient steps
        (once ``learning_starts`` env steps have been collected); curriculum bookkeeping."""
        cfg = self.config
        key, k_step, k_learn, k_reset = jax.random.split(ts.key, 4)
        params = self.stage_params(ts.curriculum.stage)
        runner, rows, records, dones = self._env_step(ts, k_step, params)
        buffer = ts.buffer.add(rows)
        env_steps = ts.env_steps + self.steps_per_update

        learner = {f: getattr(ts, f) for f in self.LEARNER_FIELDS}
        # The same test as the random actions': the first `learning_starts` env steps only collect.
        learning = (ts.env_steps >= cfg.learning_starts) & (buffer.size >= cfg.batch_size)
        learner, learn_info = jax.lax.cond(
            learning,
            lambda: self._learn(learner, buffer, k_learn),
            lambda: (learner, self.idle_metrics(learner)),
        )

        cstate, promote = cur.step_curriculum(
            ts.curriculum, self.tables, records, dones, self.steps_per_update
        )
        # On promotion every env restarts under the new stage's params; the buffer keeps its rows.
        runner = jax.lax.cond(
            promote,
            lambda: self._fresh_runner(k_reset, self.stage_params(cstate.stage)),
            lambda: runner,
        )
        n_done = jnp.sum(dones)
        episode_means = cur.episode_means(self.metric_names, records, dones)
        metrics = {
            **learn_info,
            "learning": learning.astype(jnp.float32),
            "reward_mean": masked_mean(rows["reward"], rows["mask"]),
            "alive_share": jnp.mean(rows["mask"].astype(jnp.float32)),
            "buffer_size": buffer.size.astype(jnp.float32),
            "episodes": n_done.astype(jnp.float32),
            "stage": cstate.stage.astype(jnp.float32),
            "promoted": promote.astype(jnp.float32),
            **episode_means,
        }
        new_ts = ts.replace(
            **learner,
            buffer=buffer,
            runner=runner,
            curriculum=cstate,
            key=key,
            update=ts.update + 1,
            env_steps=env_steps,
        )
        return new_ts, metrics

    def run(self, ts: Any, num_updates: int) -> tuple[Any, dict[str, Array]]:
        """``num_updates`` updates in one ``lax.scan``; metrics stacked ``(num_updates,)``."""
        return jax.lax.scan(lambda s, _: self.update(s), ts, None, length=num_updates)

    def train(self, ts: Any, num_updates: int) -> tuple[Any, dict[str, Array]]:
        """The same as :meth:`run`."""
        return self.run(ts, num_updates)


# ------------------------------------------------------------------------------------------ API
def learned_policy(
    env: MultiAgentEnv,
    actor_params: PyTree,
    config: Any,
    config_cls: type,
    make_config: Callable[[Any], Any],
    networks: Callable[[MultiAgentEnv, Any], tuple[nn.Module, nn.Module]],
    deterministic: bool = True,
    actor: nn.Module | None = None,
) -> Any:
    """A trained off-policy actor as a :class:`stigmax.core.policy.Policy`, without a trainer: the
    actor is rebuilt by ``networks(env, config)`` (or given)."""
    from stigmax.policies.learned import LearnedPolicy

    if not isinstance(config, config_cls):
        config = make_config(config)
    if actor is None:
        actor = networks(env, config)[0]
    return LearnedPolicy(env, actor, actor_params, deterministic)


def make_train_fn(
    trainer_cls: type,
    config_cls: type,
    make_config: Callable[[Any], Any],
    config: Any,
    env: MultiAgentEnv | None,
    curriculum: cur.Curriculum | None,
    actor: nn.Module | None,
    critic: nn.Module | None,
) -> Callable[[Array], tuple[Any, dict[str, Array]]]:
    """``train(key) -> (final state, per-update metrics)`` of ``trainer_cls``; pure and jittable;
    the trainer is ``train.trainer``."""
    if not isinstance(config, config_cls):
        config = make_config(config)
    if env is None:
        raise ValueError(f"{trainer_cls.NAME}: make_train needs an env with a Box action space")
    trainer = trainer_cls(env, config, curriculum, actor, critic)

    def train(key: Array) -> tuple[Any, dict[str, Array]]:
        return trainer.run(trainer.init(key), trainer.num_updates)

    train.trainer = trainer  # type: ignore[attr-defined]
    return train
