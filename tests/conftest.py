"""Test setup: CPU JAX with the persistent compilation cache under the checkout."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "disable")

from arj.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


def _log_compiles(path: str) -> None:
    """With ``ARJ_COMPILE_LOG=<file>``: append ``test<TAB>function<TAB>seconds`` for every XLA compilation (or
    persistent-cache load) to ``<file>.<worker>``: where the suite's time goes."""
    from jax import monitoring

    out = f"{path}.{os.environ.get('PYTEST_XDIST_WORKER', 'main')}"

    def listen(event, duration, fun_name="?", **_):
        if event == "/jax/core/compile/backend_compile_duration":
            test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0]
            with open(out, "a") as f:
                f.write(f"{test}\t{fun_name}\t{duration:.3f}\n")

    monitoring.register_event_duration_secs_listener(listen)


if os.environ.get("ARJ_COMPILE_LOG"):
    _log_compiles(os.environ["ARJ_COMPILE_LOG"])


import gc  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs_after_each_module():
    """Drop the in-memory compiled programs after each test module (they reload from the persistent cache):
    one worker compiling hundreds of programs ran XLA:CPU's JIT out of mappable code memory
    ("LLVM ERROR: Unable to allocate section memory" / a worker aborted in backend_compile)."""
    yield
    import jax

    jax.clear_caches()
    gc.collect()
