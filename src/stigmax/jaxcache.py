"""Opt-in persistent compilation cache, called by the edges (CLI, tests, benchmarks), never on import.

XLA compiles of a full env step take seconds on a 2-core CPU. JAX can keep compiled executables on disk
and reuse them across processes (pytest workers, repeated CLI runs). Library modules never call this;
entry points do.
"""

from __future__ import annotations

import os
from pathlib import Path


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turns on JAX's persistent cache in ``path`` (default ``$STIGMAX_CACHE`` or ``~/.cache/stigmax/jax``)."""
    import jax

    target = Path(
        path or os.environ.get("STIGMAX_CACHE") or Path.home() / ".cache" / "stigmax" / "jax"
    )
    target.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(target))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return target
