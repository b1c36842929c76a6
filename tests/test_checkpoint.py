"""Checkpoint store: bit-exact round trips, pruning, clear errors, and crash leftovers."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from absl import logging as absl_logging
from flax import struct

from stigmax.training.checkpoint import Checkpointer


@struct.dataclass
class TrainState:
    params: dict
    opt_state: optax.OptState
    key: jax.Array
    update: jax.Array
    alive: jax.Array
    lr: float = struct.field(pytree_node=False, default=3e-4)


def make_state(seed: int = 0) -> TrainState:
    rng = np.random.default_rng(seed)
    kernel = rng.standard_normal((3, 4)).astype(np.float32)
    # Values whose bits a lossy path would change: NaN, -0.0, a denormal, inf.
    kernel[0, :4] = [np.nan, -0.0, np.float32(1e-45), np.inf]
    params = {"dense": {"kernel": jnp.asarray(kernel), "bias": jnp.full((4,), seed, jnp.float32)}}
    tx = optax.chain(optax.clip_by_global_norm(1.0), optax.adam(1e-3))
    opt_state = tx.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = tx.update(grads, opt_state, params)  # non-zero moments, count == 1
    return TrainState(
        params=params,
        opt_state=opt_state,
        key=jax.random.PRNGKey(seed + 7),
        update=jnp.int32(seed * 10 + 1),
        alive=jnp.array([True, False, True]),
    )


def bits(x) -> bytes:
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        x = jax.random.key_data(x)
    return np.asarray(x).tobytes()


def assert_identical(a, b) -> None:
    assert jax.tree.structure(a) == jax.tree.structure(b)
    for (path, x), y in zip(
        jax.tree_util.tree_flatten_with_path(a)[0], jax.tree.leaves(b), strict=True
    ):
        assert type(x) is type(y) or isinstance(y, jax.Array), path
        assert x.dtype == y.dtype, path
        assert x.shape == y.shape, path
        assert bits(x) == bits(y), path


@pytest.fixture
def ckpt_dir(tmp_path: Path) -> Path:
    return tmp_path / "ckpt"


def test_round_trip_bit_identical(ckpt_dir: Path) -> None:
    state = make_state(1)
    extra = {
        "train": state,
        "np_counter": np.arange(5, dtype=np.int32),
        "typed_key": jax.random.key(3),
        "flags": jnp.zeros((2, 2), bool),
    }
    meta = {"config": {"lr": 3e-4, "layers": [64, 64]}, "env": "foraging", "loss": np.float32(0.5)}
    before = jax.tree.map(bits, extra)
    with Checkpointer(ckpt_dir) as ckpt:
        ckpt.save(12, extra, meta)
        # Saving neither donates nor modifies the caller's arrays.
        assert not any(x.is_deleted() for x in jax.tree.leaves(extra) if isinstance(x, jax.Array))
        assert jax.tree.map(bits, extra) == before
        template = {
            "train": make_state(0),
            "np_counter": np.zeros(5, np.int32),
            "typed_key": jax.random.key(0),
            "flags": jnp.ones((2, 2), bool),
        }
        restored, restored_meta = ckpt.restore(template)

    assert_identical(extra, restored)
    train = restored["train"]
    assert isinstance(train, TrainState) and train.lr == 3e-4
    adam = train.opt_state[1][0]
    assert isinstance(adam, optax.ScaleByAdamState) and adam.count.dtype == jnp.int32
    assert int(adam.count) == 1
    assert train.key.dtype == jnp.uint32 and train.update.dtype == jnp.int32
    assert train.alive.dtype == jnp.bool_
    assert isinstance(restored["np_counter"], np.ndarray)
    assert restored["typed_key"].dtype == jax.random.key(0).dtype
    assert restored_meta == {
        "config": {"lr": 3e-4, "layers": [64, 64]},
        "env": "foraging",
        "loss": 0.5,
    }
    assert meta["loss"] == np.float32(0.5)  # the caller's dict is not rewritten


def test_zero_size_leaves_round_trip(ckpt_dir: Path) -> None:
    # A feed-forward trainer's hidden states are (B, 0) arrays; orbax alone refuses to write them.
    state = {
        "carry": jnp.zeros((6, 0), jnp.float32),
        "w": jnp.arange(4.0),
        "i": np.zeros((0,), np.int32),
    }
    with Checkpointer(ckpt_dir) as ckpt:
        ckpt.save(1, state, {})
        restored, _ = ckpt.restore(jax.eval_shape(lambda: state))
        assert restored["carry"].shape == (6, 0) and restored["carry"].dtype == jnp.float32
        assert restored["i"].shape == (0,)
        np.testing.assert_array_equal(restored["w"], np.arange(4.0))
        # The layout still records the real shape: a template with another empty shape is refused.
        with pytest.raises(ValueError, match="carry"):
            ckpt.restore({**state, "carry": jnp.zeros((5, 0), jnp.float32)})


def test_abstract_template_and_new_instance(ckpt_dir: Path) -> None:
    state = make_state(2)
    with Checkpointer(ckpt_dir) as ckpt:
        ckpt.save(0, state, {"a": 1})
    with Checkpointer(ckpt_dir) as ckpt:  # a restarted process
        assert ckpt.latest_step() == 0
        restored, _ = ckpt.restore(jax.eval_shape(make_state))
        assert ckpt.restore_metadata() == {"a": 1}
    assert_identical(state, restored)


def test_latest_step_pruning_and_specific_step(ckpt_dir: Path) -> None:
    with Checkpointer(ckpt_dir, max_to_keep=2) as ckpt:
        assert ckpt.latest_step() is None and ckpt.all_steps() == []
        for step in (0, 5, 10):
            ckpt.save(step, make_state(step), {"step": step})
            assert ckpt.latest_step() == step
        assert ckpt.all_steps() == [5, 10]
        assert sorted(p.name for p in ckpt_dir.iterdir() if p.name.isdigit()) == ["10", "5"]

        old, old_meta = ckpt.restore(make_state(), step=5)
        assert_identical(make_state(5), old)
        assert old_meta == {"step": 5}
        assert ckpt.restore_metadata(10) == {"step": 10}
        _, latest_meta = ckpt.restore(make_state())
        assert latest_meta == {"step": 10}


def test_missing_checkpoint_errors(ckpt_dir: Path) -> None:
    with Checkpointer(ckpt_dir) as ckpt:
        with pytest.raises(FileNotFoundError) as err:
            ckpt.restore(make_state())
        assert str(err.value) == f"no checkpoint in {ckpt_dir}; steps found: []"
        with pytest.raises(FileNotFoundError, match="no checkpoint in"):
            ckpt.restore_metadata()
        ckpt.save(2, make_state(), {})
        ckpt.save(4, make_state(), {})
        with pytest.raises(FileNotFoundError) as err:
            ckpt.restore(make_state(), step=7)
        assert str(err.value) == f"step 7 not in {ckpt_dir}; available: [2, 4]"
        with pytest.raises(FileNotFoundError, match=r"step 3 not in .*available: \[2, 4\]"):
            ckpt.restore_metadata(3)


def test_template_mismatch_errors(ckpt_dir: Path) -> None:
    with Checkpointer(ckpt_dir) as ckpt:
        ckpt.save(1, make_state(), {})
        where = re.escape(f"step 1 in {ckpt_dir}")

        wrong_shape = make_state().replace(alive=jnp.zeros(5, bool))
        with pytest.raises(ValueError, match=where) as err:
            ckpt.restore(wrong_shape)
        assert ".alive has shape (5,) in the template but (3,) in the checkpoint" in str(err.value)

        state = make_state()
        params = {"dense": {**state.params["dense"], "kernel": jnp.zeros((4, 4), jnp.float32)}}
        with pytest.raises(ValueError, match=re.escape("(4, 4) in the template but (3, 4)")) as err:
            ckpt.restore(state.replace(params=params))
        assert ".params['dense']['kernel']" in str(err.value)

        with pytest.raises(ValueError, match=r"\.update has dtype float32 .* but int32"):
            ckpt.restore(state.replace(update=jnp.float32(0)))

        extra_leaf = {**state.params, "head": jnp.zeros(2)}
        with pytest.raises(
            ValueError, match=re.escape(".params['head'] (shape (2,) float32) is not")
        ):
            ckpt.restore(state.replace(params=extra_leaf))

        # Matching is by leaf names, like orbax's: a dict with the dataclass's field names is the
        # same tree to it, so only the missing field is reported.
        as_dict = {f: getattr(state, f) for f in ("params", "opt_state", "key", "update")}
        with pytest.raises(ValueError, match=re.escape("checkpoint leaf .alive (shape (3,) bool)")):
            ckpt.restore(as_dict)
        restored, _ = ckpt.restore({**as_dict, "alive": state.alive})
        assert isinstance(restored, dict)
        assert_identical({**as_dict, "alive": state.alive}, restored)


def test_bad_arguments(ckpt_dir: Path) -> None:
    with Checkpointer(ckpt_dir) as ckpt:
        ckpt.save(np.int64(3), make_state(), {})
        with pytest.raises(ValueError, match=r"cannot save step 3 .* latest is 3"):
            ckpt.save(3, make_state(), {})
        with pytest.raises(ValueError, match=r"cannot save step 1 .* latest is 3"):
            ckpt.save(1, make_state(), {})
        with pytest.raises(ValueError, match="step must be an int >= 0"):
            ckpt.save(-1, make_state(), {})
        with pytest.raises(TypeError, match="step must be an int"):
            ckpt.save(4.0, make_state(), {})
        with pytest.raises(TypeError, match="JSON-serialisable"):
            ckpt.save(4, make_state(), {"fn": print})
        assert ckpt.all_steps() == [3]
    with pytest.raises(ValueError, match="closed"):
        ckpt.restore(make_state())
    with pytest.raises(ValueError, match="max_to_keep"):
        Checkpointer(ckpt_dir, max_to_keep=0)


def test_leftovers_of_interrupted_saves_are_ignored(ckpt_dir: Path) -> None:
    with Checkpointer(ckpt_dir, max_to_keep=3) as ckpt:
        ckpt.save(3, make_state(3), {"step": 3})
    # What a crash can leave: orbax's tmp dir (with partial items), a numeric dir without the
    # commit marker, and unrelated folders.
    (ckpt_dir / "4.orbax-checkpoint-tmp" / "state.orbax-checkpoint-tmp").mkdir(parents=True)
    (ckpt_dir / "4.orbax-checkpoint-tmp" / "state.orbax-checkpoint-tmp" / "junk").write_text("x")
    (ckpt_dir / "9" / "state").mkdir(parents=True)
    (ckpt_dir / "tmp_upload").mkdir()

    with Checkpointer(ckpt_dir, max_to_keep=3) as ckpt:
        assert ckpt.latest_step() == 3 and ckpt.all_steps() == [3]
        restored, meta = ckpt.restore(make_state())
        assert_identical(make_state(3), restored)
        assert meta == {"step": 3}
        with pytest.raises(FileNotFoundError, match=r"step 9 in .* is incomplete"):
            ckpt.restore(make_state(), step=9)
        # The stale tmp dir of step 4 is replaced by a new save of step 4.
        ckpt.save(4, make_state(4), {"step": 4})
        assert ckpt.all_steps() == [3, 4]
        assert not (ckpt_dir / "4.orbax-checkpoint-tmp").exists()
        with pytest.raises(ValueError, match=r"incomplete 9/"):
            ckpt.save(9, make_state(), {})
        assert ckpt.restore_metadata() == {"step": 4}

    empty = ckpt_dir.parent / "only_leftovers"
    (empty / "5.orbax-checkpoint-tmp").mkdir(parents=True)
    with Checkpointer(empty) as ckpt, pytest.raises(FileNotFoundError) as err:
        ckpt.restore(make_state())
    assert str(err.value) == (
        f"no checkpoint in {empty}; steps found: [] "
        "(ignored, not complete checkpoints: ['5.orbax-checkpoint-tmp'])"
    )


def test_crash_during_commit_keeps_previous_checkpoint(
    ckpt_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # orbax is a hard dependency; the crash is injected at its final rename (a private module: if a
    # new orbax moves it, this fails and the injection point needs updating, rather than skipping).
    from orbax.checkpoint._src.path import async_path

    assert callable(getattr(async_path, "rename", None)), (
        "orbax internals changed: no orbax.checkpoint._src.path.async_path.rename to interrupt"
    )
    with Checkpointer(ckpt_dir) as ckpt:
        ckpt.save(1, make_state(1), {"step": 1})

        async def crash(src, dst):
            raise OSError("simulated crash before the final rename")

        monkeypatch.setattr(async_path, "rename", crash)
        with pytest.raises(OSError, match="simulated crash"):
            ckpt.save(2, make_state(2), {"step": 2})
        monkeypatch.undo()
        assert any(p.name.startswith("2.orbax-checkpoint-tmp") for p in ckpt_dir.iterdir())

    with Checkpointer(ckpt_dir) as ckpt:  # the restarted trainer
        assert ckpt.all_steps() == [1]
        restored, meta = ckpt.restore(make_state())
        assert_identical(make_state(1), restored)
        assert meta == {"step": 1}
        ckpt.save(2, make_state(2), {"step": 2})
        assert ckpt.latest_step() == 2


def test_orbax_info_logs_are_silenced(ckpt_dir: Path, caplog: pytest.LogCaptureFixture) -> None:
    absl_logger = logging.getLogger("absl")
    previous = absl_logging.get_verbosity()
    absl_logging.set_verbosity(absl_logging.INFO)  # as under absl.app with --verbosity=0
    try:
        with caplog.at_level(logging.INFO), Checkpointer(ckpt_dir) as ckpt:
            ckpt.save(0, {"x": jnp.zeros(3)}, {})
            ckpt.restore({"x": jnp.zeros(3)})
            assert absl_logger.level == logging.INFO  # the caller's setting is back after each call
        noisy = [r for r in caplog.records if r.name == "absl" and r.levelno < logging.WARNING]
        assert noisy == []
    finally:
        absl_logging.set_verbosity(previous)
