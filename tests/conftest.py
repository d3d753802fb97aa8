"""Test setup: CPU JAX with the persistent compilation cache under the checkout."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "disable")

from arj.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()
