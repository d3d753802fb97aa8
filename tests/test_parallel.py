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


def test_row_helpers_equal_the_eager_tree_maps_and_compile_once_per_tree():
    """take_rows / head_rows / add_batch_axis / where_rows / stack_trees / concat_trees give the values of the
    per-array eager ops, keep the committed state of their inputs and compile one program per pytree."""
    import jax.numpy as jnp

    tm = jax.tree_util.tree_map
    tree = {"a": jnp.arange(12.0).reshape(4, 3), "b": jnp.arange(4, dtype=jnp.int32), "c": jnp.ones((4, 2, 2), bool)}
    other = tm(lambda x: x + 1 if x.dtype != bool else ~x, tree)
    pick = np.array([True, False, True, False])

    def same(got, want):
        assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
        for g, w in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
            assert g.dtype == w.dtype and g.shape == w.shape
            np.testing.assert_array_equal(np.asarray(g), np.asarray(w))

    same(parallel.take_rows(tree, [3, 0, 0]), tm(lambda x: x[np.array([3, 0, 0])], tree))
    same(parallel.take_rows(tree, 2), tm(lambda x: x[2], tree))
    same(parallel.take_rows(tree, -1), tm(lambda x: x[-1], tree))
    same(parallel.head_rows(tree, 3), tm(lambda x: x[:3], tree))
    same(parallel.add_batch_axis(tree), tm(lambda x: x[None], tree))
    same(parallel.where_rows(pick, tree, other),
         tm(lambda x, y: jnp.where(pick.reshape((-1,) + (1,) * (x.ndim - 1)), y, x), tree, other))
    same(parallel.stack_trees([tree, other]), tm(lambda *x: jnp.stack(x), tree, other))
    same(parallel.concat_trees([tree, other]), tm(lambda *x: jnp.concatenate(x), tree, other))
    assert not parallel.take_rows(tree, 0)["a"].committed
    dev = jax.device_put(tree, jax.devices()[0])
    assert parallel.head_rows(dev, 2)["b"].committed and parallel.take_rows(dev, [1])["c"].committed
    # one compiled program for the whole tree, not one per array
    from jax import monitoring

    names = []

    def listen(event, d, fun_name="?", **_):
        if event.endswith("backend_compile_duration"):
            names.append(fun_name)

    arrays = {"x": np.zeros((5, 7), np.float32), "y": np.zeros((5, 9), np.float32), "z": np.zeros((5, 11), np.int32)}
    monitoring.register_event_duration_secs_listener(listen)
    try:
        parallel.take_rows(arrays, [4, 1])
    finally:
        monitoring.unregister_event_duration_listener(listen)
    assert len(names) == 1, names


def test_row_helpers_refuse_out_of_range_rows_and_bad_picks():
    """JAX clamps an out-of-range index silently: the row helpers refuse it, and a bad ``pick`` or a tree without
    one shared leading axis, with one error naming the argument."""
    tree = {"a": np.zeros((4, 3), np.float32), "b": np.zeros(4, np.int32)}
    for bad in (4, -5, [0, 4], [[0]], 1.5, [0.0]):
        with pytest.raises(ValueError, match=r"take_rows idx=.*\[-4, 4\)"):
            parallel.take_rows(tree, bad)
    for bad in (5, -1, 2.0, True):
        with pytest.raises(ValueError, match=r"head_rows k=.*\[0, 4\]"):
            parallel.head_rows(tree, bad)
    for bad in (np.ones(3, bool), np.ones(4, np.int32), [1, 0, 1, 0]):
        with pytest.raises(ValueError, match=r"where_rows pick.*bool\[4\]"):
            parallel.where_rows(bad, tree, tree)
    with pytest.raises(ValueError, match="one leading"):
        parallel.take_rows({"a": np.zeros((4, 3)), "b": np.zeros(5)}, 0)
    with pytest.raises(ValueError, match="one leading"):
        parallel.head_rows({"a": np.float32(1.0)}, 0)
    assert parallel.head_rows(tree, 0)["a"].shape == (0, 3) and parallel.take_rows(tree, np.int64(-4))["b"].shape == ()


def test_the_suite_runs_with_unbounded_tracing_caches():
    """tests/conftest.py lifts JAX's tracing-cache bound before jax is imported (a full cache made one physics
    program lower to other code, and compile again, in workers that had run other modules); a JAX release that
    builds its caches another way fails here instead of silently compiling programs twice."""
    from jax._src import pjit

    assert pjit._infer_params_cached.cache_info().maxsize == -1
