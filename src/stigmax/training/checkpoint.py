"""Checkpoint store of the training runner, on top of orbax-checkpoint.

A :class:`Checkpointer` keeps the newest ``max_to_keep`` train states of one directory under their
update counter, saved atomically, and restores against a template after checking each leaf's shape
and dtype against the stored layout (orbax would cast silently). The on-disk layout and the rules
for leftovers are in ``docs/training.md``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import operator
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from stigmax._closing import Closing

__all__ = ["Checkpointer", "PyTree"]

PyTree = Any

_STATE = "state"
_META = "meta"
_LAYOUT = "layout"
_ITEMS = (_STATE, _META, _LAYOUT)
_REQUIRED_ITEMS = (_STATE, _META)  # layout is optional so checkpoints without it still restore
_COMMIT_MARKER = "commit_success.txt"  # orbax's atomicity_types.COMMIT_SUCCESS_FILE
_LAYOUT_VERSION = 1


def _is_empty(x: Any) -> bool:
    shape = getattr(x, "shape", None)
    return shape is not None and hasattr(x, "dtype") and int(np.prod(shape)) == 0


def _fill_empty(tree: PyTree) -> PyTree:
    """Zero-size leaves replaced by one-element placeholders of the same dtype (see the top)."""
    return jax.tree_util.tree_map(lambda x: np.zeros((1,), x.dtype) if _is_empty(x) else x, tree)


def _fill_empty_template(template: PyTree) -> PyTree:
    return jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct((1,), x.dtype) if _is_empty(x) else x, template
    )


def _unfill_empty(restored: PyTree, template: PyTree) -> PyTree:
    return jax.tree_util.tree_map(
        lambda r, t: jax.numpy.zeros(t.shape, t.dtype) if _is_empty(t) else r, restored, template
    )


@contextlib.contextmanager
def _quiet_orbax() -> Iterator[None]:
    """Shows only orbax's warnings and errors while it runs.

    orbax logs ~40 INFO lines per save through absl; under ``absl.app`` (or a root logger at INFO)
    they would drown the trainer's own output. Only the ``absl`` logger is raised, only while this
    module calls orbax, and a level already at WARNING or above is left alone, so errors and
    warnings (and the caller's own absl configuration) stay as they were.
    """
    logger = logging.getLogger("absl")
    previous = logger.level
    if logger.getEffectiveLevel() < logging.WARNING:
        logger.setLevel(logging.WARNING)
    try:
        yield
    finally:
        logger.setLevel(previous)


def _as_step(step: Any) -> int:
    """Validates a step: the trainer's update counter, an integer >= 0 (numpy/JAX ints accepted)."""
    if isinstance(step, bool):
        raise TypeError(f"step must be an int >= 0, got the bool {step!r}")
    try:
        value = operator.index(step)
    except TypeError:
        raise TypeError(f"step must be an int >= 0, got {type(step).__name__} {step!r}") from None
    if value < 0:
        raise ValueError(f"step must be an int >= 0, got {value}")
    return value


def _json_default(obj: Any) -> Any:
    """Lets numpy/JAX scalars (a loss, a step counter) go into the metadata as plain numbers."""
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, (np.ndarray, jax.Array)) and obj.ndim == 0:
        return obj.item()
    raise TypeError(f"{type(obj).__name__} {obj!r} is not JSON-serialisable")


def _normalise_metadata(metadata: Mapping[str, Any]) -> dict[str, Any]:
    """JSON round trip up front: fails before anything is written, and the stored dict is exactly
    what :meth:`Checkpointer.restore_metadata` returns (tuples become lists, keys strings)."""
    if not isinstance(metadata, Mapping):
        raise TypeError(f"metadata must be a dict, got {type(metadata).__name__}")
    try:
        return json.loads(json.dumps(dict(metadata), default=_json_default))
    except (TypeError, ValueError) as err:
        raise TypeError(f"metadata must be JSON-serialisable: {err}") from err


@dataclasses.dataclass(frozen=True)
class _Leaf:
    """One leaf of a saved or template tree.

    ``path`` is ``jax.tree_util.keystr`` (for messages); ``key`` is the path's bare names
    (``("opt_state", "1", "0", "mu")``), which is what orbax matches on: a dataclass field, a
    namedtuple field and a dict key of the same name are interchangeable to it, so the check
    does not refuse restores orbax would do right.
    """

    path: str
    key: tuple[str, ...]
    shape: tuple[int, ...] | None  # None: a Python scalar leaf
    dtype: str  # numpy dtype name, ``key<impl>`` for PRNG key arrays, or the Python type name

    def shape_text(self) -> str:
        return f"none (a Python {self.dtype})" if self.shape is None else str(self.shape)

    def describe(self) -> str:
        kind = f"{self.dtype} scalar" if self.shape is None else f"shape {self.shape} {self.dtype}"
        return f"{self.path} ({kind})"

    def to_json(self) -> dict[str, Any]:
        shape = None if self.shape is None else list(self.shape)
        return {"path": self.path, "key": list(self.key), "shape": shape, "dtype": self.dtype}

    @classmethod
    def from_json(cls, raw: Mapping[str, Any]) -> _Leaf:
        shape = raw["shape"]
        return cls(
            path=raw["path"],
            key=tuple(raw["key"]),
            shape=None if shape is None else tuple(shape),
            dtype=raw["dtype"],
        )


def _key_name(entry: Any) -> str:
    for attr in ("name", "key", "idx"):  # GetAttrKey, DictKey / FlattenedIndexKey, SequenceKey
        if hasattr(entry, attr):
            return str(getattr(entry, attr))
    return str(entry)


def _layout(tree: PyTree) -> list[_Leaf]:
    """Path, shape and dtype of every leaf, in flattening order."""
    leaves = []
    for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
        name = jax.tree_util.keystr(path) or "<root>"
        key = tuple(_key_name(k) for k in path)
        if hasattr(leaf, "shape") and hasattr(leaf, "dtype"):
            shape = tuple(int(d) for d in leaf.shape)
            leaves.append(_Leaf(name, key, shape, str(leaf.dtype)))
        else:
            leaves.append(_Leaf(name, key, None, type(leaf).__name__))
    return leaves


def _check_template(template: PyTree, stored: list[_Leaf], where: str) -> None:
    """Raises ValueError naming the first template leaf that does not match the stored layout."""
    stored_by_key = {leaf.key: leaf for leaf in stored}
    template_keys = set()
    for leaf in _layout(template):
        template_keys.add(leaf.key)
        saved = stored_by_key.get(leaf.key)
        if saved is None:
            raise ValueError(
                f"template does not match {where}: template leaf {leaf.describe()} is not in the "
                f"checkpoint, which has {len(stored)} leaves"
            )
        if leaf.shape != saved.shape:
            raise ValueError(
                f"template does not match {where}: leaf {leaf.path} has shape {leaf.shape_text()} "
                f"in the template but {saved.shape_text()} in the checkpoint"
            )
        if leaf.dtype != saved.dtype:
            raise ValueError(
                f"template does not match {where}: leaf {leaf.path} has dtype {leaf.dtype} in the "
                f"template but {saved.dtype} in the checkpoint"
            )
    extra = [leaf for leaf in stored if leaf.key not in template_keys]
    if extra:
        raise ValueError(
            f"template does not match {where}: checkpoint leaf {extra[0].describe()} is missing "
            f"from the template ({len(extra)} checkpoint leaves missing in all)"
        )


class Checkpointer(Closing):
    """Saves and restores training states (pytree + JSON metadata) by step in one directory.

    Args:
        directory: where the step directories live; created if missing.
        max_to_keep: how many of the newest checkpoints to keep; older ones are deleted after each
            successful save (never before, so a failed save cannot cost the last good one).

    Use as a context manager, or call :meth:`close`, so orbax's resources are released.
    """

    def __init__(self, directory: str | os.PathLike, max_to_keep: int = 3):
        max_to_keep = operator.index(max_to_keep)
        if max_to_keep < 1:
            raise ValueError(f"max_to_keep must be >= 1, got {max_to_keep}")
        self._directory = Path(directory).expanduser().absolute()
        self._max_to_keep = max_to_keep
        options = ocp.CheckpointManagerOptions(
            max_to_keep=max_to_keep,
            create=True,
            # A return from save() must mean "on disk": the trainer may exit or be preempted next.
            enable_async_checkpointing=False,
            # Not cleaned here: an evaluator opening the directory must not delete the trainer's
            # in-flight tmp dir. orbax replaces a stale tmp dir when its step is saved again.
            cleanup_tmp_directories=False,
        )
        with _quiet_orbax():
            self._manager = ocp.CheckpointManager(
                self._directory, options=options, item_names=_ITEMS
            )
        self._closed = False

    # ------------------------------------------------------------------------------ inspection
    @property
    def directory(self) -> Path:
        """The absolute checkpoint directory."""
        return self._directory

    @property
    def max_to_keep(self) -> int:
        """How many of the newest checkpoints are kept."""
        return self._max_to_keep

    def _scan(self) -> tuple[list[int], list[str]]:
        """Complete steps (sorted) and the names of everything else found in the directory.

        Read from disk on every call rather than from orbax's in-memory list, so steps written by
        another process show up and half-written ones never do.
        """
        steps: list[int] = []
        ignored: list[str] = []
        try:
            entries = list(self._directory.iterdir())
        except FileNotFoundError:
            return [], []
        for entry in entries:
            name = entry.name
            if name.startswith("_") and entry.is_file():  # orbax's root metadata files
                continue
            if name.isascii() and name.isdigit() and str(int(name)) == name and entry.is_dir():
                if self._is_complete(entry):
                    steps.append(int(name))
                    continue
            ignored.append(name)
        return sorted(steps), sorted(ignored)

    @staticmethod
    def _is_complete(step_dir: Path) -> bool:
        """orbax writes the commit marker into the tmp dir just before the final rename."""
        return (step_dir / _COMMIT_MARKER).is_file() and all(
            (step_dir / item).is_dir() for item in _REQUIRED_ITEMS
        )

    def all_steps(self) -> list[int]:
        """The steps of all complete checkpoints, ascending."""
        return self._scan()[0]

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None when there is none."""
        steps = self.all_steps()
        return steps[-1] if steps else None

    def _found(self, steps: list[int], ignored: list[str]) -> str:
        text = f"steps found: {steps}"
        if ignored:
            text += f" (ignored, not complete checkpoints: {ignored})"
        return text

    def _resolve_step(self, step: int | None) -> int:
        steps, ignored = self._scan()
        if step is None:
            if not steps:
                raise FileNotFoundError(
                    f"no checkpoint in {self._directory}; {self._found(steps, ignored)}"
                )
            return steps[-1]
        step = _as_step(step)
        if step not in steps:
            if str(step) in ignored:
                raise FileNotFoundError(
                    f"step {step} in {self._directory} is incomplete (no {_COMMIT_MARKER} or "
                    f"missing items: an interrupted save or copy); available: {steps}"
                )
            raise FileNotFoundError(f"step {step} not in {self._directory}; available: {steps}")
        return step

    def _check_open(self) -> None:
        if self._closed:
            raise ValueError(f"Checkpointer for {self._directory} is closed")

    # ------------------------------------------------------------------------------ save
    def save(self, step: int, state: PyTree, metadata: dict[str, Any]) -> None:
        """Writes ``state`` and ``metadata`` as checkpoint ``step``; returns once it is on disk.

        Args:
            step: the trainer's update counter; must be greater than every existing step, so
                "latest" always means "furthest trained" (to roll back, restore an older step and
                save into a fresh directory, or delete the newer steps first).
            state: any pytree of arrays (JAX, numpy, PRNG keys) and Python scalars; read, never
                donated or modified.
            metadata: JSON-serialisable dict (numpy/JAX scalars are converted to Python numbers).

        Raises:
            ValueError: ``step`` is not after the latest step, or a half-written directory of
                that step is in the way.
            TypeError: ``step`` is not an int or ``metadata`` is not JSON-serialisable.
        """
        self._check_open()
        step = _as_step(step)
        meta = _normalise_metadata(metadata)
        steps, ignored = self._scan()
        if steps and step <= steps[-1]:
            raise ValueError(
                f"cannot save step {step} in {self._directory}: steps must increase and the latest "
                f"is {steps[-1]} ({self._found(steps, ignored)}); to roll back use a new directory "
                "or delete the newer steps"
            )
        if (self._directory / str(step)).exists():
            raise ValueError(
                f"cannot save step {step} in {self._directory}: an incomplete {step}/ (no "
                f"{_COMMIT_MARKER}) is in the way; inspect and remove it first"
            )
        layout = {"version": _LAYOUT_VERSION, "leaves": [x.to_json() for x in _layout(state)]}
        args = ocp.args.Composite(
            **{
                _STATE: ocp.args.StandardSave(_fill_empty(state)),
                _META: ocp.args.JsonSave(meta),
                _LAYOUT: ocp.args.JsonSave(layout),
            }
        )
        with _quiet_orbax():
            # force: orbax would otherwise silently skip steps its save policy does not like.
            saved = self._manager.save(step, args=args, force=True)
            self._manager.wait_until_finished()
        if not saved:
            raise RuntimeError(f"orbax declined to save step {step} in {self._directory}")

    # ------------------------------------------------------------------------------ restore
    def restore(self, template: PyTree, step: int | None = None) -> tuple[PyTree, dict[str, Any]]:
        """Loads checkpoint ``step`` (None: the latest) into the structure of ``template``.

        Args:
            template: a pytree with the saved structure, shapes and dtypes, e.g. the trainer's
                freshly initialised state or its ``jax.eval_shape``; only its structure, shapes,
                dtypes and shardings are used. The result has its pytree classes (flax
                dataclasses, optax namedtuples) and leaf dtypes, with the stored values bit for bit.

        Returns:
            ``(state, metadata)``.

        Raises:
            FileNotFoundError: no checkpoint at all, or not the requested step.
            ValueError: ``template`` differs from the stored tree (first differing leaf named).
        """
        self._check_open()
        step = self._resolve_step(step)
        where = f"step {step} in {self._directory}"
        if (self._directory / str(step) / _LAYOUT).is_dir():
            with _quiet_orbax():
                raw = self._manager.restore(
                    step, args=ocp.args.Composite(**{_LAYOUT: ocp.args.JsonRestore()})
                )[_LAYOUT]
            _check_template(template, [_Leaf.from_json(x) for x in raw["leaves"]], where)
        args = ocp.args.Composite(
            **{
                _STATE: ocp.args.StandardRestore(_fill_empty_template(template)),
                _META: ocp.args.JsonRestore(),
            }
        )
        try:
            with _quiet_orbax():
                restored = self._manager.restore(step, args=args)
        except ValueError as err:  # checkpoints without a layout: orbax's own structure checks
            raise ValueError(f"cannot restore {where} into the template: {err}") from err
        return _unfill_empty(restored[_STATE], template), restored[_META]

    def restore_metadata(self, step: int | None = None) -> dict[str, Any]:
        """Only the metadata of checkpoint ``step`` (None: the latest), without reading arrays."""
        self._check_open()
        step = self._resolve_step(step)
        with _quiet_orbax():
            restored = self._manager.restore(
                step, args=ocp.args.Composite(**{_META: ocp.args.JsonRestore()})
            )
        return restored[_META]

    # ------------------------------------------------------------------------------ lifetime
    def close(self) -> None:
        """Waits for orbax's pending work and releases it; further calls raise. Idempotent."""
        if self._closed:
            return
        self._closed = True
        with _quiet_orbax():
            self._manager.close()

    def __repr__(self) -> str:
        return f"Checkpointer({str(self._directory)!r}, max_to_keep={self._max_to_keep})"
