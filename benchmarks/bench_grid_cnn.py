"""Why search-track-v0 trains at all on a CPU: the SPF and the CNN gradient, before and after.

Times, on this machine (run it alone: the numbers are wall-clock):

* the SPF of 64 drones on a 32 x 32 grid: ``lax.conv`` with 21 x 21 depthwise kernels (what the
  first version did) against :func:`stigmax.scenarios.search_track.spf_field` (FFT);
* the gradient of the three-stage convolutional encoder on 2,048 rows *inside a ``lax.scan``*
  (where PPO's epochs and updates run it): ``nn.Conv`` + ``nn.max_pool`` against
  :class:`stigmax.nets.core.ConvEncoder` (``conv2d_same``'s VJP, reshape pooling), and outside a
  loop for reference;
* search-track-v0 env steps per second (16 envs, 4 drones, random actions) with and without SPF.

Writes ``benchmarks/results/grid_cnn.json``. Usage: ``python benchmarks/bench_grid_cnn.py``.
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

import stigmax
from stigmax.evaluation.bench import machine_info
from stigmax.fileio import atomic_write_text
from stigmax.nets.core import ConvEncoder
from stigmax.scenarios.search_track import env as S


def best_ms(fn: Callable[..., Any], *args: Any, repeats: int = 3) -> float:
    """Best of ``repeats`` timed calls after one warm-up (compile) call, in milliseconds."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


class FlaxConvEncoder(nn.Module):
    """The encoder as first written: ``nn.Conv`` and ``nn.max_pool`` (same shapes as ours)."""

    channels: tuple[int, ...]
    hidden: tuple[int, ...]
    obs_shape: tuple[int, int, int]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        c, h, w = self.obs_shape
        y = jnp.transpose(x.reshape((-1, c, h, w)), (0, 2, 3, 1))
        for feats in self.channels:
            y = nn.Conv(feats, (3, 3), padding="SAME")(y)
            y = nn.relu(nn.max_pool(y, (2, 2), strides=(2, 2), padding="SAME"))
        y = y.reshape((y.shape[0], -1))
        for width in self.hidden:
            y = nn.relu(nn.Dense(width)(y))
        return y


def grad_in_scan(module: nn.Module, x: jax.Array, steps: int = 2) -> Callable[..., Any]:
    """A jitted function running ``steps`` SGD steps of the module's gradient in a ``lax.scan``."""
    params = module.init(jax.random.PRNGKey(1), x[:1])
    grad = jax.grad(lambda p, x: jnp.sum(module.apply(p, x) ** 2))

    def run(p: Any, x: jax.Array) -> Any:
        def body(p: Any, _: None) -> tuple[Any, None]:
            g = grad(p, x)
            return jax.tree_util.tree_map(lambda a, b: a - 1e-6 * b, p, g), None

        return jax.lax.scan(body, p, None, length=steps)[0]

    f = jax.jit(run)
    return lambda: f(params, x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=2048)
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "grid_cnn.json"))
    args = parser.parse_args()
    out: dict[str, Any] = {"machine": machine_info()}

    env = stigmax.make("search-track-v0")
    p, r = env.default_params, env.config.spf_kernel_radius
    maps = jax.random.uniform(jax.random.PRNGKey(0), (64, 4, 32, 32))

    def spf_lax(m: jax.Array) -> jax.Array:
        kernels = S.spf_kernels(p, r)[:, None]
        x = jnp.stack([m[:, S.TARGETS], m[:, S.ALLIES]], axis=1)
        y = jax.lax.conv_general_dilated(
            x, kernels, (1, 1), [(r, r), (r, r)], feature_group_count=2
        )
        return jnp.tanh(p.spf_searched_weight * m[:, S.SEARCHED_TARGETS] - y[:, 0] + y[:, 1])

    out["spf_ms_64_drones_32x32"] = {
        "lax_conv": best_ms(jax.jit(spf_lax), maps),
        "fft": best_ms(jax.jit(lambda m: S.spf_field(m, p, r)), maps),
    }
    print("SPF, 64 drones, ms:", out["spf_ms_64_drones_32x32"], flush=True)

    out["encoder_grad_ms_per_step"] = {}
    for grid, channels in ((32, (16, 32, 32)), (32, (8, 16, 16)), (16, (8, 16, 16))):
        shape = (6, grid, grid)
        x = jax.random.uniform(jax.random.PRNGKey(0), (args.rows, 6 * grid * grid))
        ours = ConvEncoder(shape, channels, (64, 64), layer_norm=False)
        flax_ = FlaxConvEncoder(channels, (64, 64), shape)
        key = f"grid{grid}_channels{'-'.join(map(str, channels))}_rows{args.rows}"
        row = {
            "flax_in_scan": best_ms(grad_in_scan(flax_, x), repeats=1) / 2,
            "ours_in_scan": best_ms(grad_in_scan(ours, x), repeats=1) / 2,
            "ours_no_loop": best_ms(
                jax.jit(jax.grad(lambda q, x, m=ours: jnp.sum(m.apply(q, x) ** 2))),
                ours.init(jax.random.PRNGKey(1), x[:1]),
                x,
            ),
        }
        out["encoder_grad_ms_per_step"][key] = row
        print(key, {k: round(v) for k, v in row.items()}, flush=True)

    out["env_steps_per_s_16_envs_4_drones"] = {}
    for mode in ("obs_reward", "none"):
        e = stigmax.make("search-track-v0", num_agents=4, spf_mode=mode)
        ep = e.default_params
        _, state = jax.vmap(e.reset, (0, None))(jax.random.split(jax.random.PRNGKey(0), 16), ep)

        def roll(state: Any, key: jax.Array, e: Any = e, ep: Any = ep) -> Any:
            def body(st: Any, k: jax.Array) -> tuple[Any, None]:
                a = jax.random.randint(k, (16, 4), 0, 5)
                st = jax.vmap(e.step, (0, 0, 0, None))(jax.random.split(k, 16), st, a, ep)[1]
                return st, None

            return jax.lax.scan(body, state, jax.random.split(key, 128))[0]

        ms = best_ms(jax.jit(roll), state, jax.random.PRNGKey(1), repeats=2)
        out["env_steps_per_s_16_envs_4_drones"][mode] = 16 * 128 / (ms / 1e3)
    print("env steps/s:", out["env_steps_per_s_16_envs_4_drones"], flush=True)
    atomic_write_text(Path(args.out), json.dumps(out, indent=2))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
