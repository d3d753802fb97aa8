"""Test setup: CPU JAX with the persistent compilation cache under the checkout."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("MUJOCO_GL", "disable")


def _unbounded_tracing_caches() -> None:
    """JAX's tracing caches (``weakref_lru_cache``, 2,048 entries each) without their size bound, for this test
    process only. Why: a program's lowered code dedups calls by jaxpr identity, so once a long-running worker
    has filled a cache, an evicted entry re-traced mid-program becomes a second copy of a private function; the
    code differs, its persistent-cache key differs, and the same physics program (~25 s) compiled again in
    every worker that had run other modules first. Must run before ``jax`` is imported."""
    try:
        from jaxlib import weakref_lru_cache as lib
    except ImportError:
        return
    made = lib.weakref_lru_cache

    def unbounded(context, fn, maxsize=None, *args, **kwargs):
        return made(context, fn, None, *args, **kwargs)

    lib.weakref_lru_cache = unbounded


_unbounded_tracing_caches()

from arj.jaxcache import enable_compilation_cache  # noqa: E402

enable_compilation_cache()


def _one_build_per_scene() -> None:
    """``arj.sim.make_scene`` (also as ``arj.sim.scene.make_scene``, which ``arj.sim.multi`` calls) returns the
    same ``Scene`` for the same arguments in a test process. A ``Scene`` is hashed by identity (a static argument
    of ``jax.jit``), so every test, fixture or study that built the mug scene again traced and lowered every
    program of it again (the replay alone ~5 s), even where the persistent cache then served the compilation.
    A scene is immutable and its build a pure function of the arguments; scenes of mesh files (a test may write
    another file under the same name) and unhashable arguments are built every time."""
    import functools

    from arj import sim
    from arj.sim import scene as _scene
    from arj.sim.mesh_objects import is_mesh_name

    build = _scene.make_scene
    built = functools.lru_cache(maxsize=None)(build)

    @functools.wraps(build)
    def make_scene(object_name, *args, **kwargs):
        try:
            hash((object_name, args, tuple(kwargs.items())))
        except TypeError:
            return build(object_name, *args, **kwargs)
        return build(object_name, *args, **kwargs) if is_mesh_name(object_name) else built(object_name, *args, **kwargs)

    sim.make_scene = _scene.make_scene = make_scene


_one_build_per_scene()


def _log_path() -> str:
    """``ARJ_COMPILE_LOG``'s file for this process: ``<file>.<xdist worker>`` (``.main`` without xdist)."""
    return f"{os.environ['ARJ_COMPILE_LOG']}.{os.environ.get('PYTEST_XDIST_WORKER', 'main')}"


def _log_compiles() -> None:
    """With ``ARJ_COMPILE_LOG=<file>``: append ``test<TAB>function<TAB>seconds<TAB>kind`` for every trace, lowering
    and XLA compilation (or persistent-cache load; kind ``trace`` / ``lower`` / ``compile``) to
    ``<file>.<worker>``: where the suite's time goes."""
    from jax import monitoring

    out = _log_path()

    kinds = {"/jax/core/compile/backend_compile_duration": "compile", "/jax/core/compile/jaxpr_trace_duration":
             "trace", "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower"}

    def listen(event, duration, fun_name="?", **_):
        if event in kinds:
            test = os.environ.get("PYTEST_CURRENT_TEST", "?").split(" ")[0]
            with open(out, "a") as f:
                f.write(f"{test}\t{fun_name}\t{duration:.3f}\t{kinds[event]}\n")

    monitoring.register_event_duration_secs_listener(listen)


if os.environ.get("ARJ_COMPILE_LOG"):
    _log_compiles()


import gc  # noqa: E402

import pytest  # noqa: E402


def _mapped_regions() -> int:
    """How many memory mappings this process holds (Linux; 0 where /proc is missing)."""
    try:
        with open("/proc/self/maps", "rb") as f:
            return sum(1 for _ in f)
    except OSError:
        return 0


def _map_limit() -> int:
    try:
        with open("/proc/sys/vm/max_map_count") as f:
            return int(f.read())
    except (OSError, ValueError):
        return 65530


# Drop the compiled programs once the process holds half of the kernel's mappings: XLA:CPU maps every compiled
# program's code, and a worker that compiled thousands ran out ("LLVM ERROR: Unable to allocate section memory",
# a worker aborted in backend_compile). Clearing after every module instead made every module re-trace and
# re-lower the programs it shares with earlier ones (MJX's step: ~5 s each) and recompile every eager op.
_CLEAR_AT_MAPS = int(os.environ.get("ARJ_TEST_CLEAR_AT_MAPS", _map_limit() // 2))


@pytest.fixture(autouse=True, scope="module")
def _free_compiled_programs_when_code_memory_runs_short():
    yield
    maps = _mapped_regions()
    if os.environ.get("ARJ_COMPILE_LOG"):
        with open(_log_path(), "a") as f:
            f.write(f"#maps\t{maps}\t{maps > _CLEAR_AT_MAPS}\n")
    if maps > _CLEAR_AT_MAPS:
        import jax

        jax.clear_caches()
        gc.collect()
