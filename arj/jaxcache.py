"""Layer 0: JAX's persistent compilation cache, in a folder under the checkout (git-ignored)."""
from __future__ import annotations

import os
from pathlib import Path

_REPO = Path(__file__).resolve().parent.parent


def default_cache_dir() -> Path:
    """``$ARJ_JAX_CACHE`` if set, else ``<checkout>/.jax_cache``."""
    return Path(os.environ.get("ARJ_JAX_CACHE", _REPO / ".jax_cache"))


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path:
    """Turn on JAX's persistent compilation cache at ``path`` (default ``default_cache_dir()``), caching
    every compiled program however quick its compilation. Returns the folder. Idempotent."""
    import jax

    folder = Path(path) if path is not None else default_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    return folder
