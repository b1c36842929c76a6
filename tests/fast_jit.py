"""Light XLA options for tests: compile time, not run time, is what tests pay for on a CPU.

``FAST`` turns off the expensive LLVM passes and fusion emitters, which roughly quarters compile time
of an env step; only the options this jaxlib accepts are kept (an unknown one fails compilation).
"""

from __future__ import annotations

from typing import Any

import jax

_WANTED = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
    "xla_cpu_use_fusion_emitters": False,
}


def supported_options(options: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``options`` this jaxlib's CPU compiler accepts."""
    ok = {}
    for name, value in options.items():
        try:
            jax.jit(lambda x: x + 1, compiler_options={name: value}).lower(1.0).compile()
        except Exception:
            continue
        ok[name] = value
    return ok


FAST = supported_options(_WANTED)


def fast_jit(fn: Any, **kwargs: Any) -> Any:
    """``jax.jit`` with :data:`FAST`."""
    return jax.jit(fn, compiler_options=FAST, **kwargs)
