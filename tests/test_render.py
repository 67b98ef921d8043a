"""The renderer: silhouette of a tube against the analytic one, ambient occlusion, seeded
determinism, no NaN, and gradients of a depth-image loss against finite differences.

Every scene here has the same number of curves (`M`) and every image is 32 x 32 rendered
in one chunk, so each (method, AO on/off, forward/grad) compiles once for the module: the
isolated tube's scene is padded with tiny curves far outside the view.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import phantom_jax as pj
from _reference import N as REF_N

M = 24
W = H = 32
R_TUBE = 0.1
D_EYE = 4.0
CAM = pj.Camera(eye=[0.0, 0.0, D_EYE], target=[0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0],
                fov_degrees=30.0, width=W, height=H)


def padded(points, radii):
    """`M` curves: the given ones, then tiny straight curves 1000 units away (never seen,
    never within an AO ray's reach)."""
    k = len(points)
    far = np.zeros((M - k, 4, 3))
    far[:, :, 0] = 1000.0 + 3 * np.arange(M - k)[:, None]
    far[:, :, 1] = np.linspace(0, 0.3, 4)[None]
    pts = np.concatenate([points, far])
    rad = np.concatenate([radii, np.full((M - k, 4), 0.01)])
    return pj.Curves(pts, rad)


def tube_curves():
    """A straight tube along x, radius R_TUBE, far longer than the view."""
    p = np.array([[[-3.0, 0, 0], [-1.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]]])
    return padded(p, np.full((1, 4), R_TUBE))


def ball_curves():
    """`M` random short curves packed in a ball of radius 0.35 around the origin."""
    rng = np.random.default_rng(0)
    c = rng.normal(size=(M, 3))
    c *= (0.35 * rng.random(M) ** (1 / 3) / np.linalg.norm(c, axis=1))[:, None]
    a = rng.normal(size=(M, 3))
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    s = np.linspace(-0.3, 0.3, 4)
    p = c[:, None] + s[None, :, None] * a[:, None] + 0.05 * rng.normal(size=(M, 4, 3))
    return pj.Curves(p, np.full((M, 4), 0.05))


@pytest.fixture(scope="module")
def scenes():
    return {"tube": pj.Scene(tube_curves()), "ball": pj.Scene(ball_curves())}


def analytic_rows():
    """Rows whose pixel-centre ray passes within R_TUBE of the x axis: distance of the ray
    eye + s (x, y, -1) from the axis is D |y| / sqrt(1 + y^2), whatever x."""
    y = (1 - 2 * (np.arange(H) + 0.5) / H) * np.tan(np.radians(15.0))
    return D_EYE * np.abs(y) / np.sqrt(1 + y**2) < R_TUBE


# "cylinders" (exact on a straight tube) as the second method: it shows the method option
# reaches the render's trace; every method's trace is checked against the brute-force
# minimum in test_scene. "exact" here cost ~38 s of compile (its render program) for that.
@pytest.mark.parametrize("method", ["phantom", "cylinders"])
def test_tube_silhouette_matches_analytic(scenes, method):
    L = jax.device_get(pj.render_depth(scenes["tube"], CAM, method))
    rows = analytic_rows()
    assert rows.sum() >= 2
    counts = L.hit.sum(axis=0)  # hit pixels per column
    assert np.all(np.abs(counts - rows.sum()) <= 2)  # within one pixel row per edge
    assert np.array_equal(L.hit.any(axis=1), rows)
    # depth of the central rows: the near side of the tube, D - r along the axis
    y = (1 - 2 * (np.arange(H) + 0.5) / H) * np.tan(np.radians(15.0))
    j = np.argmin(np.abs(y))
    np.testing.assert_allclose(L.depth[j, W // 2], D_EYE - R_TUBE, rtol=2e-3)
    assert np.all(np.isinf(L.depth[~L.hit])) and np.all(L.curve[~L.hit] == -1)
    assert np.all(L.curve[L.hit] == 0)


@pytest.fixture(scope="module")
def ao_images(scenes):
    f = lambda name, seed: jax.device_get(
        pj.render_layers(scenes[name], CAM, "phantom", ao_samples=4, seed=seed, ao_distance=1.0))
    return {("tube", 0): f("tube", 0), ("ball", 0): f("ball", 0), ("ball", 0, "again"): f("ball", 0),
            ("ball", 1): f("ball", 1)}


def test_ambient_occlusion_isolated_vs_dense(ao_images):
    tube, ball = ao_images[("tube", 0)], ao_images[("ball", 0)]
    # an isolated straight tube: no AO ray can hit anything, not even the tube it leaves
    assert tube.hit.sum() > 0 and np.all(tube.ao[tube.hit] == 1.0)
    # inside a dense ball of curves: occluded on average
    assert ball.hit.sum() > 50
    assert ball.ao[ball.hit].mean() < 0.85
    assert np.all(ball.ao[~ball.hit] == 1)


def test_image_is_seeded_finite_and_in_range(ao_images):
    a, b, c = ao_images[("ball", 0)], ao_images[("ball", 0, "again")], ao_images[("ball", 1)]
    np.testing.assert_array_equal(a.image, b.image)  # same seed: same image, bit for bit
    assert not np.array_equal(a.ao, c.ao)  # another seed: other AO directions
    for L in ao_images.values():
        assert L.image.shape == (H, W, 3)
        assert np.isfinite(L.image).all() and L.image.min() >= 0 and L.image.max() <= 1
        assert np.all(L.image[~L.hit] == 1.0)  # white background
    # render() returns the same image as render_layers
    img = pj.render(pj.Scene(ball_curves()), CAM, "phantom", ao_samples=4, seed=0, ao_distance=1.0)
    np.testing.assert_array_equal(np.asarray(img), a.image)


def test_save_png(tmp_path, ao_images):
    import matplotlib.image as mpimg

    path = tmp_path / "ball.png"
    pj.save_png(path, ao_images[("ball", 0)].image)
    back = mpimg.imread(path)
    assert back.shape[:2] == (H, W)
    np.testing.assert_allclose(back[..., :3], ao_images[("ball", 0)].image, atol=1 / 255 + 1e-6)


def bent_scene_curves():
    """The tube plus a bent, tapered curve in view (the gradient test's scene)."""
    c = tube_curves()
    p = np.asarray(c.points).copy()
    r = np.asarray(c.radii).copy()
    p[1] = [[-0.5, 0.35, 0.1], [-0.2, 0.2, 0.3], [0.2, 0.45, 0.0], [0.5, 0.3, -0.1]]
    r[1] = [0.08, 0.06, 0.07, 0.05]
    return pj.Curves(p, r)


def exact_depth_loss(points, radii):
    """The depth loss of the exact method by brute force, without the renderer: the closest
    exact hit of each pixel's primary ray (`CAM.rays`, unit directions: depth is s) over the
    two curves in view, summed over the pixels hit. The pairs run in chunks of
    `_reference.N`, the 64-pair exact program that test_gradients, test_scene and
    test_triangles compile too; the exact render's own programs (its traversal and its
    1024-pair re-intersection, ~33 s of compile in the suite) were compiled for this
    reference alone until 2026-12-21. That the render's trace is this brute-force minimum
    is test_scene's `test_trace_equals_brute_force`."""
    rays = CAM.rays(np.float64, flat=True)
    h = pj.trace_brute_force(pj.Curves(points[:2], radii[:2]), rays, "exact", chunk_size=REF_N)
    return np.sum(np.where(h.hit, h.s, 0.0))


# "phantom" only: the render's gradient path is method-generic (every method's hit gets its
# derivative from the one attached derivative, `_api.attach_derivatives` /
# `_geometry.hit_tangents`, at each pixel's hit and curve), and the exact
# method's implicit gradients are test_gradients'; "exact" here (until 2026-12-15) cost a
# ~25 s grad-of-render compile for no code path of its own.
@pytest.mark.parametrize("method", ["phantom"])
def test_depth_loss_gradient_matches_finite_differences(scenes, method):
    curves = bent_scene_curves()
    scene = pj.Scene(curves)  # the BVH of the unperturbed curves; steps below are tiny

    def loss(points, radii, method):
        s = eqx.tree_at(lambda s: s.curves, scene, pj.Curves(points, radii))
        L = pj.render_depth(s, CAM, method)
        return jnp.sum(jnp.where(L.hit, L.depth, 0.0))

    value, (gp, gr) = jax.value_and_grad(loss, argnums=(0, 1))(curves.points, curves.radii, method)
    gp, gr = np.asarray(gp), np.asarray(gr)
    assert np.isfinite(gp).all() and np.isfinite(gr).all()
    # the same render of the curves themselves (the brute force in the jitted stage, its
    # own derivative path): the same loss and gradient (measured 2026-12-24: equal to the bit)
    brute_value, brute = jax.value_and_grad(lambda p, r: jnp.sum(jnp.where(
        (L := pj.render_depth(pj.Curves(p, r), CAM, method)).hit, L.depth, 0.0)),
        argnums=(0, 1))(curves.points, curves.radii)
    np.testing.assert_allclose(brute_value, value, rtol=1e-12)
    np.testing.assert_allclose(brute[0], gp, rtol=0, atol=1e-9 * np.abs(gp).max())
    np.testing.assert_allclose(brute[1], gr, rtol=0, atol=1e-9 * np.abs(gr).max())
    assert np.all(gp[2:] == 0) and np.all(gr[2:] == 0)  # curves out of view: zero
    assert np.abs(gr[:2]).sum() > 1  # the radii move the depth of every hit pixel
    # reference: central differences of the exact method (the true surface), float64
    rng = np.random.default_rng(5)
    h = 1e-6
    for _ in range(2):
        vp = np.zeros_like(gp)
        vr = np.zeros_like(gr)
        vp[:2] = rng.normal(size=(2, 4, 3))
        vr[:2] = rng.normal(size=(2, 4)) * 0.3
        p0, r0 = np.asarray(curves.points), np.asarray(curves.radii)
        fd = (exact_depth_loss(p0 + h * vp, r0 + h * vr)
              - exact_depth_loss(p0 - h * vp, r0 - h * vr)) / (2 * h)
        ad = np.sum(gp * vp) + np.sum(gr * vr)
        # measured 2026-12-21 against this brute-force reference: |ad - fd| / (1 + |fd|) =
        # 3.2e-10 and 7.1e-10 (1.5e-9 and 7.1e-10 against the exact render, 2026-12-18;
        # phantom's own differences would be 1.2e-5 and 2.0e-5: its depth is the surface's
        # to its tolerance, not to roundoff, which is why the reference is exact's); the
        # bound leaves ~6x headroom over the larger of those readings
        print(f"|ad - fd| / (1 + |fd|) = {abs(ad - float(fd)) / (1 + abs(float(fd))):.2e}")
        assert abs(ad - float(fd)) <= 1e-8 * (1 + abs(float(fd))), (ad, float(fd))
