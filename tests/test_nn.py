"""arj.nn: hash RNG, initialisers, layers (against NumPy references) and models."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import nn
from arj.nn import hashrng


def test_hashrng_deterministic_and_key_forms():
    a = hashrng.uniform(hashrng.key(3), (1000,))
    b = hashrng.uniform(jnp.asarray([3, 0], jnp.uint32), (1000,))
    np.testing.assert_array_equal(a, b)
    t = hashrng.uniform(jax.random.key(3), (10,))            # typed key accepted
    r = hashrng.uniform(jax.random.PRNGKey(3), (10,))        # raw key accepted, same key data
    np.testing.assert_array_equal(t, r)
    assert not np.allclose(hashrng.uniform(hashrng.key(4), (1000,)), a)
    with pytest.raises(ValueError, match="seed"):
        hashrng.key(1.5)


def test_hashrng_outside_traces_gives_the_traced_values():
    """Outside jit / vmap, bits and split hash in NumPy: the same uint32 values as inside jit, for every key
    form and shape (and so uniform / normal / permutation draw the same numbers)."""
    for k in (hashrng.key(3), hashrng.key(2 ** 40 + 7), jax.random.PRNGKey(5), jax.random.key(1)):
        for shape in ((), (1,), (7,), (3, 5), (2, 3, 4)):
            eager, traced = hashrng.bits(k, shape), jax.jit(lambda kk: hashrng.bits(kk, shape))(k)
            assert eager.dtype == traced.dtype == jnp.uint32 and eager.shape == traced.shape == shape
            np.testing.assert_array_equal(np.asarray(eager), np.asarray(traced))
        for num in (1, 2, 5):
            np.testing.assert_array_equal(np.asarray(hashrng.split(k, num)),
                                          np.asarray(jax.jit(lambda kk: hashrng.split(kk, num))(k)))
    np.testing.assert_array_equal(np.asarray(jax.vmap(lambda kk: hashrng.bits(kk, (4,)))(hashrng.split(hashrng.key(0), 3))),
                                  np.stack([np.asarray(hashrng.bits(kk, (4,))) for kk in hashrng.split(hashrng.key(0), 3)]))
    dev = jax.device_put(hashrng.key(3), jax.devices()[0])
    assert hashrng.bits(dev, (2,)).committed and not hashrng.bits(hashrng.key(3), (2,)).committed


def test_hashrng_statistics():
    u = np.asarray(hashrng.uniform(hashrng.key(0), (200_000,)))
    assert u.min() > 0 and u.max() < 1
    assert abs(u.mean() - 0.5) < 0.005 and abs(u.var() - 1 / 12) < 0.002
    hist, _ = np.histogram(u, bins=20, range=(0, 1))
    assert hist.min() > 0.9 * hist.mean()
    z = np.asarray(hashrng.normal(hashrng.key(1), (200_000,)))
    assert abs(z.mean()) < 0.01 and abs(z.std() - 1) < 0.01
    assert abs(np.mean(np.abs(z) < 1.96) - 0.95) < 0.005
    ks = np.asarray(hashrng.split(hashrng.key(0), 1000))
    assert len({tuple(k) for k in ks}) == 1000                 # split keys all distinct
    # consecutive split keys give uncorrelated streams
    u0, u1 = (np.asarray(hashrng.uniform(k, (10_000,))) for k in ks[:2])
    assert abs(np.corrcoef(u0, u1)[0, 1]) < 0.05


def test_permutation_is_permutation_and_varies():
    p = np.asarray(hashrng.permutation(hashrng.key(5), 1280))
    np.testing.assert_array_equal(np.sort(p), np.arange(1280))
    q = np.asarray(hashrng.permutation(hashrng.fold_in(hashrng.key(5), 1), 1280))
    assert np.mean(p == q) < 0.02
    # roughly uniform: the position of element 0 over many keys
    pos = [int(np.argmax(np.asarray(hashrng.permutation(hashrng.key(s), 8)) == 0)) for s in range(800)]
    counts = np.bincount(pos, minlength=8)
    assert counts.min() > 60


@pytest.mark.parametrize("name,check", [
    ("torch", lambda w, fi, fo: np.abs(w).max() <= 1 / np.sqrt(fi) and np.abs(w).max() > 0.9 / np.sqrt(fi)),
    ("he_normal", lambda w, fi, fo: abs(w.std() - np.sqrt(2 / fi)) < 0.05 * np.sqrt(2 / fi)),
    ("he_uniform", lambda w, fi, fo: np.abs(w).max() <= np.sqrt(6 / fi)),
    ("glorot_normal", lambda w, fi, fo: abs(w.std() - np.sqrt(2 / (fi + fo))) < 0.05 * np.sqrt(2 / (fi + fo))),
    ("glorot_uniform", lambda w, fi, fo: abs(w.std() - np.sqrt(2 / (fi + fo))) < 0.05 * np.sqrt(2 / (fi + fo))),
])
def test_initialisers(name, check):
    _, p = nn.Dense(300, init=name).init(hashrng.key(0), (1, 200))
    w = np.asarray(p["w"])
    assert w.shape == (200, 300) and check(w, 200, 300)
    b = np.asarray(p["b"])
    if name == "torch":
        assert np.abs(b).max() <= 1 / np.sqrt(200) and np.abs(b).max() > 0
    else:
        assert np.all(b == 0)
    with pytest.raises(ValueError, match="initialiser"):
        nn.Dense(3, init="nope")


def test_dense_and_conv_against_numpy():
    rng = np.random.default_rng(0)
    x = rng.standard_normal((2, 6, 7, 3)).astype(np.float32)
    conv = nn.Conv(4, kernel=3, strides=1, padding="VALID")
    shape, p = conv.init(hashrng.key(0), x.shape)
    y = np.asarray(conv.apply(p, jnp.asarray(x)))
    assert shape == y.shape == (2, 4, 5, 4)
    w, b = np.asarray(p["w"]), np.asarray(p["b"])
    ref = np.zeros_like(y)
    for i in range(4):
        for j in range(5):
            ref[:, i, j] = np.einsum("nhwc,hwco->no", x[:, i:i + 3, j:j + 3], w) + b
    np.testing.assert_allclose(y, ref, atol=1e-4)
    # SAME + stride 2: ceil(H / 2)
    s2, _ = nn.Conv(4, 3, 2).init(hashrng.key(0), (2, 7, 8, 3))
    assert s2 == (2, 4, 4, 4)
    d = nn.Dense(5)
    _, pd = d.init(hashrng.key(1), (3, 4))
    xd = rng.standard_normal((3, 4)).astype(np.float32)
    np.testing.assert_allclose(d.apply(pd, xd), xd @ np.asarray(pd["w"]) + np.asarray(pd["b"]), atol=1e-5)


def test_conv_transpose_is_scatter_add():
    rng = np.random.default_rng(1)
    x = rng.standard_normal((1, 3, 4, 2)).astype(np.float32)
    layer = nn.ConvTranspose(2, kernel=3, strides=2, padding="VALID")
    _, p = layer.init(hashrng.key(0), x.shape)
    y = np.asarray(layer.apply(p, jnp.asarray(x)))[0]
    w = np.asarray(p["w"])[::-1, ::-1]
    ref = np.zeros((7, 9, 2))
    for i in range(3):
        for j in range(4):
            ref[2 * i:2 * i + 3, 2 * j:2 * j + 3] += np.einsum("c,hwco->hwo", x[0, i, j], w)
    np.testing.assert_allclose(y, ref + np.asarray(p["b"]), atol=1e-5)
    s, _ = nn.ConvTranspose(5).init(hashrng.key(0), (2, 4, 6, 3))
    assert s == (2, 8, 12, 5)


def test_pooling_and_upsample():
    x = np.random.default_rng(2).standard_normal((2, 4, 6, 3)).astype(np.float32)
    ref = x.reshape(2, 2, 2, 3, 2, 3)
    np.testing.assert_allclose(nn.MaxPool(2).apply((), x), ref.max(axis=(2, 4)), atol=1e-6)
    np.testing.assert_allclose(nn.AvgPool(2).apply((), x), ref.mean(axis=(2, 4)), atol=1e-6)
    up = np.asarray(nn.Upsample(2).apply((), x))
    assert up.shape == (2, 8, 12, 3)
    np.testing.assert_array_equal(up[:, ::2, ::2], x)
    np.testing.assert_array_equal(up[:, 1::2, 1::2], x)


def test_dropout_rate_is_drop_probability():
    x = jnp.ones((100_000,))
    layer = nn.Dropout(0.3)
    y = np.asarray(layer.apply((), x, key=hashrng.key(0), train=True))
    assert abs(np.mean(y == 0) - 0.3) < 0.01
    np.testing.assert_allclose(y[y != 0], 1 / 0.7, rtol=1e-6)
    assert abs(y.mean() - 1) < 0.02                      # inverted dropout keeps the mean
    np.testing.assert_array_equal(layer.apply((), x, key=hashrng.key(0), train=False), x)
    # traced call-time rate, vmapped
    f = jax.jit(jax.vmap(lambda r: jnp.mean(layer.apply((), x, key=hashrng.key(1), train=True,
                                                        dropout_rate=r) == 0)))
    fr = np.asarray(f(jnp.asarray([0.0, 0.1, 0.5, 0.9])))
    np.testing.assert_allclose(fr, [0.0, 0.1, 0.5, 0.9], atol=0.01)
    with pytest.raises(ValueError, match="key"):
        layer.apply((), x, train=True)
    with pytest.raises(ValueError, match="rate"):
        nn.Dropout(1.0)


def test_norm_layers():
    rng = np.random.default_rng(3)
    x = (rng.standard_normal((2, 5, 5, 8)) * 3 + 2).astype(np.float32)
    _, p = nn.LayerNorm().init(None, x.shape)
    y = np.asarray(nn.LayerNorm().apply(p, x))
    np.testing.assert_allclose(y.mean(-1), 0, atol=1e-4)
    np.testing.assert_allclose(y.std(-1), 1, atol=1e-3)
    g = nn.GroupNorm(4)
    _, pg = g.init(None, x.shape)
    yg = np.asarray(g.apply(pg, x))
    xr = x.reshape(2, 5, 5, 4, 2)
    ref = (xr - xr.mean(axis=(1, 2, 4), keepdims=True)) / np.sqrt(xr.var(axis=(1, 2, 4), keepdims=True) + 1e-5)
    np.testing.assert_allclose(yg, ref.reshape(x.shape), atol=1e-4)
    with pytest.raises(ValueError, match="groups"):
        nn.GroupNorm(3).init(None, x.shape)


def test_mlp_and_cnn_heads():
    net = nn.mlp(1, (50, 50), dropout=0.2)
    shape, p = net.init(hashrng.key(0), (5, 1))
    assert shape == (5, 1) and nn.count_params(p) == (1 * 50 + 50) + (50 * 50 + 50) + (50 + 1)
    x = jnp.linspace(-1, 1, 5)[:, None]
    np.testing.assert_array_equal(net.apply(p, x), net.apply(p, x))        # eval: deterministic
    a = net.apply(p, x, key=hashrng.key(1), train=True)
    b = net.apply(p, x, key=hashrng.key(2), train=True)
    assert not np.allclose(a, b)
    cnn = nn.cnn_regressor(3, channels=(8, 8, 16, 16), fc=(32,), heteroscedastic=True, heads=3, dropout=0.1,
                           norm="group", groups=4)
    shape, pc = cnn.init(hashrng.key(0), (2, 32, 32, 9))
    assert shape == (2, 3 * 2 * 3)
    n_conv = sum(1 for q in pc if isinstance(q, dict) and "w" in q and q["w"].ndim == 4)
    assert n_conv == 4
    out = cnn.apply(pc, jnp.ones((2, 32, 32, 9)))
    assert out.shape == (2, 18) and np.all(np.isfinite(out))


def test_unet_shapes_and_locality():
    for up in ("transpose", "nearest"):
        u = nn.unet(2, widths=(4, 8, 16), up=up, norm="group", groups=4)
        shape, p = u.init(hashrng.key(0), (1, 16, 16, 1))
        assert shape == (1, 16, 16, 2)
    x = np.zeros((1, 16, 16, 1), np.float32)
    y0 = np.asarray(u.apply(p, x))
    x[0, 8, 8, 0] = 1.0
    y1 = np.asarray(u.apply(p, x))
    assert np.abs(y1 - y0).max() > 0                       # the input reaches the output
    with pytest.raises(ValueError, match="divisible"):
        u.init(hashrng.key(0), (1, 18, 16, 1))
