"""Geometry runs its matrix products at full float32 precision on every backend.

On GPUs XLA's default precision lets float32 dots use TF32; on an H100 that moved wrist-camera depth off
MuJoCo's by more than 1e-4 m on 29 % of the pixels and the Table 5.1 mug row from 0.32 to 0.51 mm. The CPU
computes float32 either way, so these tests read the traced programs: every ``dot_general`` in the pose,
point, heightmap, camera and alignment code must ask for ``Precision.HIGHEST``."""
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from arj import align, geometry as G
from arj.sim import camera

HIGHEST = (lax.Precision.HIGHEST, lax.Precision.HIGHEST)


def _dot_precisions(fn, *args):
    """The ``precision`` parameter of every dot_general in ``fn``'s jaxpr, nested jaxprs included."""
    found = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            if eqn.primitive.name == "dot_general":
                found.append(eqn.params["precision"])
            for v in eqn.params.values():
                for sub in v if isinstance(v, (tuple, list)) else (v,):
                    if hasattr(sub, "eqns"):
                        walk(sub)
                    elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                        walk(sub.jaxpr)

    walk(jax.make_jaxpr(fn)(*args).jaxpr)
    return found


def _assert_highest(fn, *args):
    precisions = _dot_precisions(fn, *args)
    assert precisions, "expected at least one matrix product"
    assert all(p == HIGHEST for p in precisions), precisions


def test_helpers_and_a_plain_product_differ():
    """The walker sees the default precision of a plain ``@``, so the checks below can fail."""
    a = jnp.eye(3)
    assert _dot_precisions(lambda x: x @ x, a) == [None]
    _assert_highest(lambda x: G.matmul(x, x), a)
    _assert_highest(lambda x: G.einsum("ij,jk->ik", x, x), a)


def test_poses_and_points_use_full_precision():
    T = G.pose_from_xyzrpy(0.1, -0.2, 0.5, 0.3, -0.2, 0.7)
    pts = jnp.ones((5, 3))
    twist = jnp.asarray([0.1, 0.0, -0.2, 0.3, 0.1, -0.4])
    _assert_highest(lambda a: G.pose_from_xyzrpy(a[0], a[1], a[2], a[3], a[4], a[5]), jnp.arange(6.0))
    _assert_highest(G.compose, T, T)
    _assert_highest(G.invert, T)
    _assert_highest(G.transform_points, T, pts)
    _assert_highest(G.se3_exp, twist)
    _assert_highest(G.se3_log, T)


def test_heightmap_fusion_uses_full_precision():
    intr = G.d435(16, 10)
    spec = G.HeightmapSpec(x_min=-0.25, x_max=0.25, y_min=-0.25, y_max=0.25, pixel_size=0.01)
    T = G.pose_from_xyzrpy(0.0, 0.0, 0.4, np.pi, 0.0, 0.0)[None]
    _assert_highest(lambda d, t: G.fuse_heightmap(d, intr, t, spec).height, jnp.full((1, 10, 16), 0.4), T)


def test_camera_uses_full_precision():
    import mujoco
    from mujoco import mjx
    m = mujoco.MjModel.from_xml_string(
        '<mujoco><asset><material name="m"/></asset><worldbody>'
        '<geom type="plane" size="0.3 0.3 0.01" material="m"/>'
        '<geom type="box" size="0.03 0.02 0.01" pos="0 0 0.02" material="m"/></worldbody></mujoco>')
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    mm, dd = mjx.put_model(m), mjx.put_data(m, d)
    T = G.pose_from_xyzrpy(0.0, 0.0, 0.4, np.pi, 0.0, 0.0)[None]
    _assert_highest(lambda t: camera.render_depth(mm, dd, t, G.d435(16, 10)).depth, T)
    _assert_highest(lambda t: camera.render_depth(mm, dd, t, G.d435(16, 10), light=(0.0, 0.0, -1.0)).gray, T)


def test_alignment_refinement_uses_full_precision():
    img = jnp.zeros((12, 12)).at[4:8, 3:9].set(1.0)
    _assert_highest(lambda x: align._blur(x, 1.0), img)
