"""Process-wide JAX settings the library relies on. The library never flips them itself."""

from __future__ import annotations

import os

import jax


def enable_x64() -> None:
    """Switch JAX to float64 (idempotent). Call it first thing, before building JAX arrays."""
    jax.config.update("jax_enable_x64", True)


def require_x64() -> None:
    """Raise unless float64 is enabled: every public entry point calls this, so no path runs in
    float32 silently."""
    if not jax.config.jax_enable_x64:
        raise RuntimeError(
            "hybrid_ppl computes in float64, but JAX is in float32 mode: call "
            "hybrid_ppl.enable_x64() (or set JAX_ENABLE_X64=1) before using the library"
        )


def enable_compilation_cache(path: str | os.PathLike | None = None) -> str:
    """Opt in to JAX's persistent compilation cache, so a new process reuses the programs that an
    earlier one compiled (a first fit drops from tens of seconds to a few). ``path`` defaults to
    ``$HYBRID_PPL_CACHE`` or ``~/.cache/hybrid_ppl/jax``. Returns the directory used."""
    path = os.fspath(path or os.environ.get("HYBRID_PPL_CACHE")
                     or os.path.join(os.path.expanduser("~"), ".cache", "hybrid_ppl", "jax"))
    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return path
