"""Test-wide setup: one persistent JAX compilation cache shared by all pytest workers."""

from __future__ import annotations

from pathlib import Path

from stigmax.jaxcache import enable_compilation_cache

enable_compilation_cache(Path(__file__).resolve().parent.parent / ".jax_cache")
