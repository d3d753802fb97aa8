"""arj.optim: one step of each optimizer against its closed form on a small pytree; traced learning rates;
clipping; schedules."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from arj import optim

P = {"a": jnp.asarray([1.0, -2.0]), "b": (jnp.asarray([[0.5, 3.0], [-1.0, 0.0]]),)}
G = {"a": jnp.asarray([0.1, 0.4]), "b": (jnp.asarray([[-0.2, 1.0], [0.0, 2.0]]),)}


def leaves(t):
    return [np.asarray(x, np.float64) for x in jax.tree_util.tree_leaves(t)]


def test_sgd_momentum_two_steps():
    opt = optim.sgd(momentum=0.9)
    s = opt.init(P)
    p1, s = opt.update(G, s, P, 0.1, weight_decay=0.01)
    p2, s = opt.update(G, s, p1, 0.1, weight_decay=0.01)
    for p0, g, q1, q2 in zip(leaves(P), leaves(G), leaves(p1), leaves(p2)):
        g1 = g + 0.01 * p0
        v1 = g1
        e1 = p0 - 0.1 * v1
        g2 = g + 0.01 * e1
        v2 = 0.9 * v1 + g2
        np.testing.assert_allclose(q1, e1, rtol=1e-6)
        np.testing.assert_allclose(q2, e1 - 0.1 * v2, rtol=1e-6)
    assert int(s.count) == 2
    pn, _ = optim.sgd(0.9, nesterov=True).update(G, optim.sgd().init(P), P, 0.1)
    for p0, g, q in zip(leaves(P), leaves(G), leaves(pn)):
        np.testing.assert_allclose(q, p0 - 0.1 * (g + 0.9 * g), rtol=1e-6)


def _np_adam(p, g_fn, steps, lr, b1=0.9, b2=0.999, eps=1e-8, wd=0.0, decoupled=False):
    m = np.zeros_like(p)
    v = np.zeros_like(p)
    for t in range(1, steps + 1):
        g = g_fn(p)
        if not decoupled:
            g = g + wd * p
        m = b1 * m + (1 - b1) * g
        v = b2 * v + (1 - b2) * g * g
        if decoupled:
            p = p - lr * wd * p
        p = p - lr * (m / (1 - b1 ** t)) / (np.sqrt(v / (1 - b2 ** t)) + eps)
    return p


def test_adam_first_step_closed_form():
    opt = optim.adam()
    p1, s = opt.update(G, opt.init(P), P, 0.01)
    for p0, g, q in zip(leaves(P), leaves(G), leaves(p1)):
        np.testing.assert_allclose(q, p0 - 0.01 * g / (np.abs(g) + 1e-8), rtol=1e-5, atol=1e-7)
    assert int(s.count) == 1


@pytest.mark.parametrize("decoupled", [False, True])
def test_adam_adamw_five_steps_on_quadratic(decoupled):
    target = np.asarray([0.3, -1.0, 2.0])
    loss = lambda p: 0.5 * jnp.sum((p["w"] - target) ** 2)
    opt = optim.adamw() if decoupled else optim.adam()
    p = {"w": jnp.asarray([1.0, 1.0, 1.0])}
    s = opt.init(p)
    for _ in range(5):
        p, s = opt.update(jax.grad(loss)(p), s, p, 0.05, weight_decay=0.1)
    ref = _np_adam(np.ones(3), lambda q: q - target, 5, 0.05, wd=0.1, decoupled=decoupled)
    np.testing.assert_allclose(np.asarray(p["w"]), ref, rtol=1e-5)
    other = _np_adam(np.ones(3), lambda q: q - target, 5, 0.05, wd=0.1, decoupled=not decoupled)
    assert not np.allclose(np.asarray(p["w"]), other, rtol=1e-6)      # L2 and decoupled differ


def test_traced_learning_rate_vmapped():
    opt = optim.adam()
    lrs = jnp.asarray([0.0, 0.01, 0.1])
    f = jax.jit(jax.vmap(lambda lr: opt.update(G, opt.init(P), P, lr)[0]))
    out = f(lrs)
    for i, lr in enumerate([0.0, 0.01, 0.1]):
        single = opt.update(G, opt.init(P), P, lr)[0]
        for a, b in zip(leaves(jax.tree_util.tree_map(lambda x: x[i], out)), leaves(single)):
            np.testing.assert_allclose(a, b, rtol=1e-6)
    np.testing.assert_allclose(leaves(jax.tree_util.tree_map(lambda x: x[0], out))[0], leaves(P)[0])


def test_clip_by_global_norm():
    n = np.sqrt(sum(float(np.sum(x ** 2)) for x in leaves(G)))
    c, norm = optim.clip_by_global_norm(G, 1.0)
    np.testing.assert_allclose(float(norm), n, rtol=1e-6)
    np.testing.assert_allclose(float(optim.global_norm(c)), 1.0, rtol=1e-6)
    for a, b in zip(leaves(c), leaves(G)):
        np.testing.assert_allclose(a, b / n, rtol=1e-6)
    same, _ = optim.clip_by_global_norm(G, 100.0)
    for a, b in zip(leaves(same), leaves(G)):
        np.testing.assert_array_equal(a, b)
    unclipped, _ = optim.clip_by_global_norm(G, jnp.inf)
    for a, b in zip(leaves(unclipped), leaves(G)):
        np.testing.assert_array_equal(a, b)


def test_schedules():
    c = optim.cosine_decay(1.0, 100, final_fraction=0.1)
    np.testing.assert_allclose([float(c(0)), float(c(50)), float(c(100)), float(c(200))], [1.0, 0.55, 0.1, 0.1],
                               atol=1e-6)
    w = optim.linear_warmup(2.0, 4)
    np.testing.assert_allclose([float(w(s)) for s in range(6)], [0.5, 1.0, 1.5, 2.0, 2.0, 2.0])
    wc = optim.warmup_cosine(1.0, 10, 110)
    np.testing.assert_allclose(float(wc(9)), 1.0, atol=1e-6)
    np.testing.assert_allclose(float(wc(10)), 1.0, atol=1e-6)
    np.testing.assert_allclose(float(wc(60)), 0.5, atol=1e-6)
    np.testing.assert_allclose(float(wc(110)), 0.0, atol=1e-6)
    # traced base learning rate
    f = jax.jit(lambda lr, s: optim.make_schedule("cosine", lr, 100)(s))
    np.testing.assert_allclose(float(f(0.2, 50)), 0.1, atol=1e-6)
    with pytest.raises(ValueError, match="schedule"):
        optim.make_schedule("bogus", 1.0, 10)
    with pytest.raises(ValueError, match="optimizer"):
        optim.get_optimizer("rmsprop")
