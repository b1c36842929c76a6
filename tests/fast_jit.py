"""Light XLA options for tests: compile time, not run time, is what tests pay for on a CPU.

``LIGHT_OPTIONS`` turns off the expensive LLVM passes and fusion emitters, which roughly thirds the
compile time of an env step or a tiny trainer; run time grows (up to about 3x on a training loop), a
net saving on every test measured. ``conftest.py`` sets them for the whole test process through
``XLA_FLAGS`` (:func:`with_light_flags`, before JAX starts its backend), so the programs the package
compiles itself (the training loop, evaluation, the CLI) are light too; ``STIGMAX_TEST_XLA=full``
runs the suite with XLA's default (production) options instead.

:func:`fast_jit` / :data:`FAST` are the per-function form: ``jax.jit`` with the options this jaxlib
accepts (an unknown one fails compilation), light whatever ``XLA_FLAGS`` says.
"""

from __future__ import annotations

from typing import Any

import jax

LIGHT_OPTIONS = {
    "xla_backend_optimization_level": 0,
    "xla_llvm_disable_expensive_passes": True,
    "xla_cpu_use_fusion_emitters": False,
}


def with_light_flags(xla_flags: str) -> str:
    """``xla_flags`` (an ``XLA_FLAGS`` value) with :data:`LIGHT_OPTIONS` added where it does not set
    them already."""
    flags = xla_flags.split()
    given = {f.split("=")[0] for f in flags}
    for name, value in LIGHT_OPTIONS.items():
        if f"--{name}" not in given:
            flags.append(f"--{name}={str(value).lower()}")
    return " ".join(flags)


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


_fast: dict[str, Any] | None = None


def __getattr__(name: str) -> Any:
    """``FAST``: :data:`LIGHT_OPTIONS` this jaxlib accepts, found on first use (it compiles, so
    importing this module does not start JAX's backend before ``conftest`` sets ``XLA_FLAGS``)."""
    global _fast
    if name == "FAST":
        if _fast is None:
            _fast = supported_options(LIGHT_OPTIONS)
        return _fast
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def fast_jit(fn: Any, **kwargs: Any) -> Any:
    """``jax.jit`` with :data:`FAST`."""
    return jax.jit(fn, compiler_options=__getattr__("FAST"), **kwargs)
