"""arj.parallel on this process' devices (one CPU device in the suite; the multi-device checks run in
subprocesses with forced host devices: tests/test_sweep.py and tests/test_imitation.py)."""
import jax
import numpy as np
import pytest

from arj import parallel
from arj.config import ConfigError


def test_padded_size_and_pad_leading():
    assert [parallel.padded_size(k, 4) for k in (1, 3, 4, 5, 8)] == [4, 4, 4, 8, 8]
    x = np.arange(6, dtype=np.float32).reshape(3, 2)
    p = parallel.pad_leading(x, 5)
    assert p.shape == (5, 2)
    np.testing.assert_array_equal(p[:3], x)
    np.testing.assert_array_equal(p[3:], np.repeat(x[-1:], 2, 0))
    np.testing.assert_array_equal(parallel.pad_leading(x, 3), x)
    with pytest.raises(ValueError, match="size"):
        parallel.pad_leading(x, 2)
    with pytest.raises(ValueError, match="n_items"):
        parallel.padded_size(0, 2)


def test_select_devices_and_mesh():
    n = jax.device_count()
    assert len(parallel.select_devices()) == n and len(parallel.select_devices(0)) == n
    assert len(parallel.select_devices(1)) == 1
    with pytest.raises(ConfigError, match=f"devices={n + 1}: expected 1..{n}"):
        parallel.select_devices(n + 1)
    mesh = parallel.make_mesh(1, "scenes")
    assert mesh.axis_names == ("scenes",) and mesh.devices.size == 1


def test_shard_leading_places_and_checks():
    mesh = parallel.make_mesh(None, "batch")
    n = mesh.devices.size
    tree = {"a": np.arange(2 * n, dtype=np.float32), "b": np.ones((2 * n, 3), np.int32)}
    out = parallel.shard_leading(mesh)(tree)
    np.testing.assert_array_equal(np.asarray(out["a"]), tree["a"])
    assert out["b"].sharding.spec == jax.sharding.PartitionSpec("batch")
    if n > 1:
        with pytest.raises(ValueError, match="divisible"):
            parallel.shard_leading(mesh)(np.zeros(n + 1))
    with pytest.raises(ValueError, match="divisible"):
        parallel.shard_leading(mesh)(np.float32(1.0))


def test_commit_to_one_device_makes_host_and_device_inputs_lower_alike():
    """A jitted program lowers differently for committed and uncommitted inputs (so it compiled twice);
    ``commit_to_one_device`` commits both kinds to one device, and keeps a tree laid over several devices."""
    import jax
    import jax.numpy as jnp

    from arj.parallel import commit_to_one_device

    f = jax.jit(lambda a, b: a * b)
    host = (jnp.ones(3), jnp.ones(3))                                 # uncommitted
    dev = jax.device_put(host, jax.devices()[0])                      # committed
    assert not host[0].committed and dev[0].committed
    assert f.lower(*host).as_text() != f.lower(*dev).as_text()        # the failure this guards against
    a, b = commit_to_one_device(host), commit_to_one_device(dev)
    assert a[0].committed and b[1].committed
    assert f.lower(*a).as_text() == f.lower(*b).as_text()
    like = commit_to_one_device(host, like=dev)
    assert like[0].devices() == dev[0].devices()
    assert commit_to_one_device(()) == ()
    assert not parallel.spans_devices(host) and not parallel.spans_devices(dev) and not parallel.spans_devices(())
    assert jax.jit(lambda a: commit_to_one_device((a, 2 * a))[1])(jnp.ones(2)).tolist() == [2.0, 2.0]   # traced


def test_the_suite_runs_with_unbounded_tracing_caches():
    """tests/conftest.py lifts JAX's tracing-cache bound before jax is imported (a full cache made one physics
    program lower to other code, and compile again, in workers that had run other modules); a JAX release that
    builds its caches another way fails here instead of silently compiling programs twice."""
    from jax._src import pjit

    assert pjit._infer_params_cached.cache_info().maxsize == -1
