"""Integration grid, FCM, image orientation, time step, lumped mass, loading."""
import nibabel as nib
import numpy as np
import pytest

from fuzzy_mtled.preprocessing import DiscretisationSettings, InputError, Materials, build_model, classify, load_image
from fuzzy_mtled.preprocessing.domain import boundary_integral, make_domain
from fuzzy_mtled.preprocessing.fcm import fuzzy_c_means
from fuzzy_mtled.preprocessing.image import Image
from fuzzy_mtled.preprocessing.integration import build_integration
from fuzzy_mtled.preprocessing.mask import compute_mask
from tests.blocks import Block, rotation, write_block_case
from tests.models import phantom_model
from tests.phantoms import brain_phantom, small_tumour_phantom


def disc_domain(spacing=(1.0, 1.0)):
    x, y = np.meshgrid(np.arange(60), np.arange(48), indexing="ij")
    mask = ((x - 30) / 26.0) ** 2 + ((y - 24) / 20.0) ** 2 <= 1
    return make_domain(mask, spacing, [-10.0, 5.0])


@pytest.mark.parametrize("gauss", [1, 2, 3])
def test_integration_weights_sum_to_the_enclosed_area_and_first_moments(gauss):
    """Every point lies inside the smooth surface, the weights sum to the area it encloses exactly, and the first
    moments are those of the enclosed region (its centroid, by the divergence theorem on the polyline) up to the
    cut cells' share (measured 1e-4 relative)."""
    dom = disc_domain()
    ip = build_integration(dom, cell_size=3.0, gauss_per_cell=gauss)
    assert dom.contains(ip.positions).all()
    np.testing.assert_allclose(ip.weights.sum(), dom.volume, rtol=1e-12)
    s = dom.surface
    # int x_a dA = (1/2) flux of x_a^2 e_a: midpoint rule per segment is exact for the quadratic along a segment
    # only up to the segment's length squared, so compare at that level
    a, b = s.vertices[s.elements[:, 0]], s.vertices[s.elements[:, 1]]
    sq = (a**2 + a * b + b**2) / 3.0  # the mean of x_a^2 along each segment
    exact = 0.5 * np.einsum("s,sd,sd->d", s.weights, sq, s.normals)
    np.testing.assert_allclose((ip.weights[:, None] * ip.positions).sum(axis=0), exact, rtol=2e-3)


def test_the_smooth_surface_of_a_voxelised_disc():
    """The faired surface of a disc of radius 20 mm (1 mm voxels) is that circle: closed (its vector areas sum to
    zero), its points within 0.005 mm of one circle whose radius is 20 mm within 0.02 mm (the chords' sagitta), its
    normals within 0.1 degree of the radial direction (measured 0.0012 mm, 19.993 mm, 0.011 degree); the signed distance
    grid is the distance to it."""
    x, y = np.meshgrid(np.arange(50) - 24.5, np.arange(50) - 24.5, indexing="ij")
    dom = make_domain(x**2 + y**2 <= 20.0**2, (1.0, 1.0), (-24.5, -24.5))
    s = dom.surface
    np.testing.assert_allclose((s.weights[:, None] * s.normals).sum(axis=0), 0.0, atol=1e-9)
    r = np.linalg.norm(s.points, axis=1)
    assert np.abs(r - r.mean()).max() <= 0.005 and abs(r.mean() - 20.0) <= 0.02, (r.min(), r.max())
    np.testing.assert_allclose(s.volume, np.pi * r.mean() ** 2, rtol=1e-3)
    radial = s.points / r[:, None]
    assert np.degrees(np.arccos(np.clip(np.einsum("sd,sd->s", radial, s.normals), -1, 1))).max() <= 0.1
    g = np.linalg.norm(np.stack(np.gradient(dom.sdf, *dom.spacing)), axis=0)
    near = np.abs(dom.sdf) < 3.0
    np.testing.assert_allclose(g[near], 1.0, atol=0.05)
    np.testing.assert_allclose(dom.signed_distance(s.points), 0.0, atol=0.01)


def _quadric_slope_error(surface, centre, axes, R=None):
    """(rms, max): the angle [rad] between each element's normal and the true normal of the ellipse / ellipsoid
    sum ((R^T (x - centre)) / axes)^2 = 1 at the element's centroid scaled onto it, rms weighted by the elements'
    measure."""
    R = np.eye(len(axes)) if R is None else R
    q = (surface.points - centre) @ R
    on = q / np.sqrt(np.sum((q / axes) ** 2, axis=1))[:, None]
    n = (on / np.asarray(axes) ** 2) @ R.T
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    ang = np.arccos(np.clip(np.einsum("sd,sd->s", n, surface.normals), -1.0, 1.0))
    return float(np.sqrt(np.sum(surface.weights * ang**2) / surface.weights.sum())), float(ang.max())


@pytest.mark.parametrize("axes, angle", [((40.0, 40.0), 0.0), ((20.0, 20.0), 0.0), ((10.0, 10.0), 0.0),
                                         ((36.0, 27.0), 0.63), ((45.0, 30.0), 1.62), ((80.0, 60.0), 2.41)])
def test_the_faired_surface_of_a_digitised_circle_or_ellipse_has_no_staircase_ripple(axes, angle):
    """Digitised circles and ellipses (1 mm voxels, centres off the grid, the ellipses at an angle to it): the normals'
    rms error is at most 0.01 rad (measured 0.0004-0.0069; the smoothed mask's 0.5 contour alone: 0.047-0.063,
    docs/solver.md), and every voxel centre lies on its own side of the surface."""
    from fuzzy_mtled.preprocessing.surface import build_surface, distance_to_surface

    a = np.asarray(axes)
    n = int(2 * a.max() + 14)
    centre = np.array([a.max() + 6.31, a.max() + 6.77])
    c, s_ = np.cos(angle), np.sin(angle)
    R = np.array([[c, -s_], [s_, c]])
    x = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2).astype(float)
    mask = (np.sum((((x - centre) @ R) / a) ** 2, axis=1) <= 1.0).reshape(n, n)
    surf = build_surface(mask, (1.0, 1.0), (0.0, 0.0))
    rms, worst = _quadric_slope_error(surf, centre, a, R)
    assert rms <= 0.01, (rms, worst)
    # every voxel on its own side: the side of the nearest element, for the centres within two voxels of the surface
    d = distance_to_surface(surf, x, (1.0, 1.0))
    near = d < 2.0
    from scipy.spatial import cKDTree

    _, k = cKDTree(surf.points).query(x[near], k=1)
    side = np.einsum("nd,nd->n", x[near] - surf.points[k], surf.normals[k]) > 0
    wrong = side == mask.ravel()[near]
    assert not wrong[d[near] > 1e-3].any()


@pytest.mark.slow
@pytest.mark.parametrize("axes", [(15.0, 15.0, 15.0), (24.0, 20.0, 17.0)])
def test_the_faired_surface_of_a_digitised_sphere_or_ellipsoid_has_no_staircase_ripple(axes):
    """A digitised sphere and ellipsoid (1 mm voxels): the normals' rms error is at most 0.01 rad (measured 0.0064 and
    0.0065; the smoothed mask's 0.5 contour alone: 0.034 and 0.037)."""
    from fuzzy_mtled.preprocessing.surface import build_surface

    a = np.asarray(axes)
    shape = tuple(int(2 * v + 14) for v in a)
    centre = a + 6 + np.array([0.55, 0.72, 0.6])
    g = np.meshgrid(*[np.arange(k) for k in shape], indexing="ij")
    mask = sum(((g[i] - centre[i]) / a[i]) ** 2 for i in range(3)) <= 1.0
    surf = build_surface(mask, (1.0, 1.0, 1.0), (0.0, 0.0, 0.0))
    rms, worst = _quadric_slope_error(surf, centre, a)
    assert rms <= 0.01, (rms, worst)


@pytest.mark.parametrize("sigma, off", [(0.0, (0.0, 0.0, 0.0)), (1.0, (0.051, 0.0033, 8.6e-5)),
                                         (1.5, (0.217, 0.055, 0.0096)), (2.0, (0.478, 0.196, 0.066))])
def test_the_surface_smoothing_rounds_a_convex_corner_and_keeps_flat_faces(sigma, off):
    """Without fairing, a 30 x 30 voxel square: on an axis-aligned face the smoothed mask's contour lies on the voxel
    face (smoothing a half-space keeps its 0.5 level), except near the corners, which the smoothing rounds: the
    face's point 2 / 3 / 4 voxels from a corner lies ``off`` voxel outside the surface (docs/solver.md). Without
    smoothing only the corner voxel's chamfer is cut."""
    mask = np.zeros((40, 40), bool)
    mask[5:35, 5:35] = True
    dom = make_domain(mask, (1.0, 1.0), (0.0, 0.0), smoothing=sigma, fairing=False)
    k = np.array([2.0, 3.0, 4.0, 10.0])  # voxels from the corner (4.5, 34.5) along the face x = 4.5
    gap = dom.signed_distance(np.stack([np.full_like(k, 4.5), 34.5 - k], axis=1))
    np.testing.assert_allclose(gap[:3], off, rtol=0.03, atol=1e-5)
    np.testing.assert_allclose(gap[3], 0.0, atol=1e-9)


def test_the_case_files_surface_keys_reach_the_model(tmp_path):
    """``[discretisation] surface_smoothing`` [voxels] and ``surface_fairing`` make the model's surface: the same domain
    as make_domain's with them. Unfaired, the 24 x 18 mm block loses at its four corners what a square does
    (measured 3.786 and 8.144 mm^2 at 1 and 1.5 voxels: each corner is cut like a quarter disc of radius 2.1 and 3.1
    voxels, about 2 sigma); faired, every voxel stays on its side (its faces may move within their voxels, so its area
    stays within half a voxel of the perimeter, 42 mm^2, of the voxels': measured 437.3 mm^2)."""
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.pipeline import prepare

    path = write_block_case(str(tmp_path), Block([24.0, 18.0], rotation(2, [0.0]), 0.3), 1.0)
    vol = {}
    for sigma, fair in ((1.0, False), (1.5, False), (1.5, True)):
        case = load_case(path, [f"discretisation.surface_smoothing={sigma}", f"discretisation.surface_fairing={str(fair).lower()}"])[0]
        m = prepare(case).model
        vol[sigma, fair] = m.domain.volume
        ref = make_domain(m.domain.mask, m.domain.spacing, m.domain.origin, smoothing=sigma, fairing=fair)
        np.testing.assert_allclose(m.domain.sdf, ref.sdf, atol=1e-12)
    # the defaults, in a case file that names neither key
    with open(path) as f:
        text = f.read()
    assert "surface_fairing = false\n" in text
    with open(path, "w") as f:
        f.write(text.replace("surface_fairing = false\n", ""))
    d = load_case(path)[0]["discretisation"]
    assert d["surface_smoothing"] == 1.5 and d["surface_fairing"] is True
    np.testing.assert_allclose(432.0 - np.array([vol[1.0, False], vol[1.5, False]]), [3.786, 8.144], rtol=1e-3)
    assert abs(vol[1.5, True] - 432.0) < 0.5 * 84.0 and vol[1.5, True] != vol[1.5, False], vol


def test_init_is_in_the_images_own_intensities():
    """The same image in other units (x 700 + 30) with its init in those units classifies the same; the centroids come
    back in the image's units (the working scale is the 1st-99th percentile inside the mask, so one hot voxel does not
    move it)."""
    img, mask, _ = brain_phantom(shape=(70, 56))
    names = ["parenchyma", "ventricles", "tumour"]
    ref = classify(Image(img, np.ones(2), np.zeros(2), np.eye(3), "p"), [], mask, names, [0.5, 0.1, 0.9])
    hot = img * 700.0 + 30.0
    other = classify(Image(hot, np.ones(2), np.zeros(2), np.eye(3), "p"), [], mask, names, [380.0, 100.0, 660.0])
    np.testing.assert_allclose(other.memberships, ref.memberships, atol=1e-5)
    np.testing.assert_allclose(other.centroids, ref.centroids * 700.0 + 30.0, rtol=1e-5)
    np.testing.assert_allclose(other.init.ravel(), [380.0, 100.0, 660.0], rtol=1e-12)


@pytest.mark.parametrize("radius, hold", [(4.0, {"fixed": ["tumour"]}), (2.8, {"fixed": ["tumour"]}),
                                          (2.8, {"seeds": "sphere"})])
def test_a_small_tumour_held_by_its_centroid_stays_a_tumour(radius, hold):
    """A tumour of 0.3 % (radius 4 voxels) or 0.1 % (2.8) of a 3D brain whose intensity lies between two large
    classes: plain FCM absorbs it (its centroid ends at the parenchyma's: refused, naming the class); held at its init
    or at a seed sphere's median intensity, its core (the tumour's voxels a voxel inside its boundary, clear of the
    partial volumes) has a median tumour membership of at least 0.9."""
    img, mask, labels, centre = small_tumour_phantom(tumour_radius=radius)
    im = Image(img, np.full(3, 2.0), np.zeros(3), np.eye(4), "phantom")
    names = ["parenchyma", "ventricles", "tumour"]
    assert (labels == 2).sum() / mask.sum() < (0.004 if radius == 4.0 else 0.0015)
    with pytest.raises(InputError, match="class 'tumour' ended at"):
        classify(im, [], mask, names, [0.45, 0.95, 0.70])
    if hold.get("seeds"):
        seed = np.linalg.norm(np.indices(mask.shape).reshape(3, -1).T - centre, axis=1).reshape(mask.shape) <= 1.5
        cl = classify(im, [], mask, names, [0.45, 0.95, 0.40], seeds={"tumour": seed})
    else:
        cl = classify(im, [], mask, names, [0.45, 0.95, 0.70], **hold)
    from scipy import ndimage

    core = ndimage.binary_erosion(labels == 2)
    assert core.sum() >= 20 and np.median(cl.memberships[2][core]) >= 0.9, np.median(cl.memberships[2][core])
    report = {r["name"]: r for r in cl.report()}
    assert report["tumour"]["fixed"] and report["tumour"]["core_voxels"] >= 0.5 * (labels == 2).sum()


def test_the_mixing_rules_blend_the_classes_as_their_formulas_say():
    """A point half ventricle (10 Pa, 0.1), half parenchyma (3000 Pa, 0.49): eq. 12 gives E = 1505 Pa; the harmonic rule
    1 / E = 0.5 / 10 + 0.5 / 3000 (19.93 Pa); the compliance rule mixes 1 / mu and 1 / kappa and recovers E and nu from
    them (its mu is the harmonic mean of the mu's). Pure classes keep their own values under every rule."""
    from fuzzy_mtled.preprocessing.materials import bulk_modulus, mix, shear_modulus

    u = np.array([[0.5, 0.5], [1.0, 0.0], [0.0, 1.0]])
    E_k, nu_k = [10.0, 3000.0], [0.1, 0.49]
    for rule in ("linear", "harmonic", "compliance"):
        E, nu = mix(u, E_k, nu_k, rule)
        np.testing.assert_allclose(E[1:], E_k, rtol=1e-12)
        np.testing.assert_allclose(nu[1:], nu_k, rtol=1e-12)
    np.testing.assert_allclose(mix(u, E_k, nu_k, "linear")[0][0], 1505.0)
    np.testing.assert_allclose(mix(u, E_k, nu_k, "harmonic")[0][0], 1.0 / (0.5 / 10.0 + 0.5 / 3000.0))
    E, nu = mix(u, E_k, nu_k, "compliance")
    mu_k, kappa_k = shear_modulus(np.array(E_k), np.array(nu_k)), bulk_modulus(np.array(E_k), np.array(nu_k))
    np.testing.assert_allclose(shear_modulus(E[0], nu[0]), 1.0 / np.mean(1.0 / mu_k), rtol=1e-12)
    np.testing.assert_allclose(bulk_modulus(E[0], nu[0]), 1.0 / np.mean(1.0 / kappa_k), rtol=1e-12)


def test_divergence_theorem_on_a_linear_field():
    """sum_q w_q div v = flux of v through the smooth surface, v(x) = A x + b."""
    dom = disc_domain(spacing=(0.8, 1.2))
    A = np.array([[0.3, -1.1], [0.7, 2.0]])
    ip = build_integration(dom, cell_size=2.4, gauss_per_cell=2)
    volume_side = np.trace(A) * ip.weights.sum()
    flux = boundary_integral(dom, lambda x: x @ A.T + np.array([0.5, -2.0]))
    np.testing.assert_allclose(volume_side, flux, rtol=1e-10)


def test_fcm_classifies_a_blurred_noisy_phantom_and_keeps_class_order():
    img, mask, labels = brain_phantom(shape=(120, 100), blur=1.0, noise=0.03)
    x = img[mask][:, None]
    init = np.array([[0.45], [0.15], [0.85]])  # parenchyma, ventricles, tumour
    res = fuzzy_c_means(x, init)
    np.testing.assert_allclose(res.memberships.sum(axis=1), 1.0, atol=1e-12)
    assert res.converged
    acc = np.mean(np.argmax(res.memberships, axis=1) == labels[mask])
    assert acc >= 0.95, acc
    # naming the classes in another order permutes the memberships the same way
    perm = [2, 0, 1]
    res2 = fuzzy_c_means(x, init[perm])
    np.testing.assert_allclose(res2.memberships, res.memberships[:, perm], atol=1e-5)


def _nifti_model(tmp_path, data, affine, name):
    p = tmp_path / name
    nib.save(nib.Nifti1Image(data, affine), p)
    im = load_image(str(p))
    mask = compute_mask(im.data)
    cl = classify(im, [], mask, ["parenchyma", "ventricles", "tumour"], [0.5, 0.1, 0.9])
    return build_model(im, mask, cl, Materials([3000, 10, 6000], [0.49, 0.1, 0.49]), DiscretisationSettings(node_spacing=4.0))


def test_flipped_or_permuted_affine_gives_the_same_world_model(tmp_path):
    img, _, _ = brain_phantom(shape=(60, 50), noise=0.0)
    vol = np.repeat(img[:, :, None], 1, axis=2).astype(np.float32)
    A = np.diag([1.0, 1.0, 1.0, 1.0])
    A[:3, 3] = [-30.0, -20.0, 4.0]
    ref = _nifti_model(tmp_path, vol, A, "ref.nii.gz")
    # x flipped: voxel i now holds what was at nx-1-i, affine maps it to the same world point
    B = A.copy()
    B[0, 0] = -1.0
    B[0, 3] = A[0, 3] + (vol.shape[0] - 1)
    flipped = _nifti_model(tmp_path, vol[::-1].copy(), B, "flip.nii.gz")
    # x and y swapped in storage
    P = np.zeros((4, 4))
    P[0, 1] = P[1, 0] = P[2, 2] = P[3, 3] = 1.0
    P[:3, 3] = A[:3, 3]
    swapped = _nifti_model(tmp_path, vol.transpose(1, 0, 2).copy(), P, "swap.nii.gz")
    for other in (flipped, swapped):
        np.testing.assert_allclose(np.sort(other.nodes, axis=0), np.sort(ref.nodes, axis=0), atol=1e-9)
        np.testing.assert_allclose(other.weights.sum(), ref.weights.sum(), rtol=1e-12)
        np.testing.assert_allclose(np.sort(other.E), np.sort(ref.E), rtol=1e-9)


def test_the_solver_mass_is_the_lumped_mass_scaled_point_by_point():
    """The mass the solver steps with (System.mass): unscaled, the body's mass (rho * 1e-6 per mm^d in the
    solver's consistent unit, Pa s^2 mm^(d-2)); scaled (adaptive DR), each point's share is multiplied by
    (dt safety / dt_q)^2, so every point's critical step becomes dt * safety."""
    from fuzzy_mtled.taichi_kernels.system import build_system, fictitious_density_scale

    m = phantom_model()
    plain = build_system(m, mass_scaling=False)
    np.testing.assert_allclose(plain.mass.sum(), 1000.0 * 1e-6 * m.weights.sum(), rtol=1e-12)
    scaled = build_system(m, safety=1.1)
    scale = fictitious_density_scale(m.dt_points, m.dt, 1.1)
    # dt = min dt_q / safety: the point that sets it keeps its mass, the others (softer) are lighter
    assert abs(scale.max() - 1.0) <= 1e-12 and scale.min() < 0.01
    np.testing.assert_allclose(scaled.mass.sum(), 1000.0 * 1e-6 * (scale * m.weights).sum(), rtol=1e-12)


def test_stable_time_step_bounds_the_largest_eigenvalue():
    """dt_q (Joldes et al. 2012) is a lower bound of the true critical step 2/sqrt(lambda_max(M^-1 K))."""
    from fuzzy_mtled.taichi_kernels.reference import internal_forces
    from fuzzy_mtled.taichi_kernels.system import build_system

    m = phantom_model(node_spacing=6.0)
    s = build_system(m, mass_scaling=False)
    n = m.n_nodes * 2
    K = np.zeros((n, n))
    h = 1e-7
    for k in range(n):
        u = np.zeros(n)
        u[k] = h
        fp, _ = internal_forces(s, u.reshape(-1, 2))
        fm, _ = internal_forces(s, -u.reshape(-1, 2))
        K[:, k] = -(fp - fm).ravel() / (2 * h)
    Minv = np.repeat(1.0 / s.mass, 2)
    lam = np.max(np.abs(np.linalg.eigvals(Minv[:, None] * K)))
    dt_true = 2.0 / np.sqrt(lam)
    assert m.dt_points.min() <= dt_true
    assert m.dt_points.min() >= dt_true / 6.0, (m.dt_points.min(), dt_true)
    # undamped explicit run of the linearised model: stable at dt, blows up at 1.2x the critical step
    def run(dt, steps=3000):
        rng = np.random.default_rng(0)
        u0 = rng.standard_normal(n) * 1e-3
        up, uc = u0.copy(), u0.copy()
        with np.errstate(all="ignore"):
            for _ in range(steps):
                un = 2 * uc - up - dt * dt * Minv * (K @ uc)
                up, uc = uc, un
                if not np.abs(uc).max() < 1e6:
                    return np.inf
        return np.abs(uc).max()
    assert run(m.dt) < 1e-2
    assert run(1.2 * dt_true) > 1e3


def test_craniotomy_loads_the_surface_near_the_centre_inward():
    m = phantom_model()
    ld = m.loading
    assert ld.loaded.any() and not (ld.loaded & ld.contact).any()
    assert np.all(m.surface[ld.loaded])
    assert np.all(np.einsum("nd,nd->n", ld.prescribed[ld.loaded], m.normals[ld.loaded]) < 0)  # inward
    np.testing.assert_allclose(np.linalg.norm(ld.prescribed, axis=1).max(), 3.0, rtol=0.05)
    with pytest.raises(InputError, match="from the brain surface"):
        phantom_model(loading={"type": "craniotomy", "centre": [300.0, 300.0], "radius": 15.0, "depth": 3.0})


def test_craniotomy_direction_follows_the_surface_not_the_voxel_staircase():
    """On a voxelised ellipse the loading normal is within 3 degrees of the exact ellipse normal at every
    boundary face, and turns like it from face to face (within 1 degree); so does the skull's own normal, the faired
    surface's (the smoothed mask's contour alone turned by several degrees more at the steps, which sheared the
    surface layer under a 7 mm load)."""
    from fuzzy_mtled.preprocessing.boundary import loading_normals
    from fuzzy_mtled.preprocessing.domain import boundary_points

    dom = disc_domain()
    faces, _ = boundary_points(dom)
    ring = faces[np.argsort(np.arctan2(faces[:, 1] - 29.0, (faces[:, 0] - 20.0) / 26.0 * 20.0))]
    p = (ring - [20.0, 29.0]) / [26.0, 20.0]  # ellipse centre (-10 + 30, 5 + 24), semi-axes 26 and 20 mm
    exact = p / [26.0, 20.0]
    exact /= np.linalg.norm(exact, axis=1, keepdims=True)
    n = loading_normals(dom, ring)
    angle = np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", n, exact), -1, 1)))
    assert angle.max() < 3.0, angle.max()
    def turn(v):
        return np.degrees(np.arccos(np.clip(np.einsum("nd,nd->n", v, np.roll(v, -1, axis=0)), -1, 1)))

    excess = turn(n) - turn(exact)
    raw_excess = turn(dom.outward_normal(ring)) - turn(exact)
    assert np.abs(excess).max() < 1.0 and np.abs(raw_excess).max() < 1.0, (np.abs(excess).max(), raw_excess.max())


def test_spacing_too_coarse_is_an_error():
    with pytest.raises(InputError, match="node_spacing"):
        phantom_model(node_spacing=40.0)


def _ellipse_with_a_core(core_name: str):
    """A 70 x 60 voxel ellipse (1 mm voxels) whose disc of radius 6 mm at the centre is the class ``core_name``
    (crisp memberships): (Image, mask, Classification)."""
    from fuzzy_mtled.preprocessing.image import Image
    from fuzzy_mtled.preprocessing.model import Classification

    x, y = np.meshgrid(np.arange(70), np.arange(60), indexing="ij")
    mask = ((x - 35) / 31.0) ** 2 + ((y - 30) / 26.0) ** 2 <= 1
    u1 = (((x - 35) ** 2 + (y - 30) ** 2 <= 6**2) & mask).astype(float)
    cl = Classification(names=("tissue", core_name), memberships=np.stack([mask - u1, u1]), centroids=np.zeros((2, 1)), iterations=0)
    return Image(mask.astype(float), np.ones(2), np.zeros(2), np.eye(3), "disc"), mask, cl


def test_refined_cloud_halves_the_spacing_near_a_class_and_still_reproduces_linear_fields():
    """refine near a soft disc (memberships of class 1): interior nodes within the band are at half the
    spacing, those far from it at the spacing; MLS on the graded cloud still reproduces an affine field
    exactly (F = I + A at every integration point: the patch test), and the surface nodes are unchanged."""
    from scipy.spatial import cKDTree

    from fuzzy_mtled.taichi_kernels import reference
    from fuzzy_mtled.taichi_kernels.system import build_system

    im, mask, cl = _ellipse_with_a_core("soft")
    mats, kw = Materials([3000.0, 10.0], [0.49, 0.1]), dict(node_spacing=4.0, cell_size=1.0)
    plain = build_model(im, mask, cl, mats, DiscretisationSettings(**kw))
    fine = build_model(im, mask, cl, mats, DiscretisationSettings(refine=[1], refine_band=5.0, **kw))
    assert np.array_equal(fine.nodes[fine.surface], plain.nodes[plain.surface])
    gap = cKDTree(fine.nodes).query(fine.nodes, k=2)[0][:, 1]
    r = np.linalg.norm(fine.nodes - [35.0, 30.0], axis=1)
    interior = ~fine.surface
    near, far = interior & (r <= 8.0), interior & (r >= 18.0)
    assert near.sum() >= 20 and far.sum() >= 20
    np.testing.assert_allclose(np.median(gap[near]), 2.0, rtol=0.05)
    np.testing.assert_allclose(np.median(gap[far]), 4.0, rtol=0.05)
    assert gap.min() >= 0.35 * 4.0 - 1e-9  # the two lattices do not crowd where they meet
    A = np.array([[0.02, -0.01], [0.015, 0.03]])
    F = reference.deformation_gradients(build_system(fine), fine.nodes @ A.T)
    np.testing.assert_allclose(F, np.broadcast_to(np.eye(2) + A, F.shape), rtol=0, atol=1e-10)


def test_refined_cloud_at_the_default_cell_size_has_no_spurious_modes():
    """The background cells in the refined region are split in 2^d, so the points per node stay those of the
    coarse grid there: the linear stiffness of a free disc, refined near a marked (equally stiff) core at the
    default cell size, has the 3 rigid-body modes and then the plain cloud's lowest deformation mode (the uniform
    cells alone leave nodal patterns that strain no point: negative and near-zero eigenvalues). The weights
    still sum to the enclosed area."""
    from scipy.linalg import eigh

    from fuzzy_mtled.taichi_kernels import reference
    from fuzzy_mtled.taichi_kernels.system import build_system

    im, mask, cl = _ellipse_with_a_core("marked")
    mats = Materials([3000.0, 3000.0], [0.3, 0.3])

    def lowest_eigenvalues(m, k=4):
        """The k lowest eigenvalues [1/s^2] of M^-1 K_sym, K by central differences of the internal forces."""
        sys, n, eps = build_system(m), m.nodes.size, 1e-6
        K = np.zeros((n, n))
        for i in range(n):
            du = np.zeros(n)
            du[i] = eps
            K[:, i] = -(reference.internal_forces(sys, du.reshape(-1, 2))[0] - reference.internal_forces(sys, -du.reshape(-1, 2))[0]).ravel() / (2 * eps)
        return eigh(0.5 * (K + K.T), np.diag(np.repeat(m.mass, 2)), eigvals_only=True)[:k]

    plain = build_model(im, mask, cl, mats, DiscretisationSettings(node_spacing=4.0), contact=False)
    fine = build_model(im, mask, cl, mats, DiscretisationSettings(node_spacing=4.0, refine=[1], refine_band=5.0), contact=False)
    assert len(fine.nodes) >= len(plain.nodes) + 50
    np.testing.assert_allclose(fine.weights.sum(), plain.weights.sum(), rtol=1e-12)
    lam_plain, lam_fine = lowest_eigenvalues(plain), lowest_eigenvalues(fine)
    assert np.all(np.abs(lam_fine[:3]) <= 0.02 * lam_plain[3])  # rigid-body modes
    assert lam_fine[3] >= 0.9 * lam_plain[3]


def test_refined_3d_cloud_keeps_the_points_per_node_and_the_volume():
    """3D: the split cells (8 per cell) give the refined band the coarse grid's integration points per node,
    the weights still sum to the enclosed volume, and an affine field is reproduced exactly (F = I + A)."""
    from fuzzy_mtled.preprocessing.image import Image
    from fuzzy_mtled.preprocessing.model import Classification
    from fuzzy_mtled.taichi_kernels import reference
    from fuzzy_mtled.taichi_kernels.system import build_system

    x = np.stack(np.meshgrid(*(np.arange(n) for n in (30, 26, 22)), indexing="ij"), -1) * 2.0  # mm, 2 mm voxels
    c = np.array([29.0, 25.0, 21.0])
    mask = (((x - c) / [27.0, 23.0, 19.0]) ** 2).sum(-1) <= 1
    u1 = ((np.linalg.norm(x - c, axis=-1) <= 6.0) & mask).astype(float)
    cl = Classification(names=("tissue", "marked"), memberships=np.stack([mask - u1, u1]), centroids=np.zeros((2, 1)), iterations=0)
    im = Image(mask.astype(float), np.full(3, 2.0), np.zeros(3), np.diag([2.0, 2.0, 2.0, 1.0]), "ellipsoid")
    mats = Materials([3000.0, 3000.0], [0.3, 0.3])
    plain = build_model(im, mask, cl, mats, DiscretisationSettings(node_spacing=4.0), contact=False)
    fine = build_model(im, mask, cl, mats, DiscretisationSettings(node_spacing=4.0, refine=[1], refine_band=4.0), contact=False)
    np.testing.assert_allclose(fine.weights.sum(), plain.weights.sum(), rtol=1e-12)
    r_nodes, r_points = np.linalg.norm(fine.nodes - c, axis=1), np.linalg.norm(fine.points - c, axis=1)
    core = (r_nodes <= 8.0).sum(), (r_points <= 8.0).sum()
    assert core[0] >= 8 * (np.linalg.norm(plain.nodes - c, axis=1) <= 8.0).sum() * 0.6  # nodes at half the spacing
    ratio_plain = len(plain.weights) / len(plain.nodes)
    assert core[1] / core[0] >= 0.8 * ratio_plain
    A = np.array([[0.02, -0.01, 0.005], [0.015, 0.03, -0.02], [0.0, 0.01, -0.025]])
    F = reference.deformation_gradients(build_system(fine), fine.nodes @ A.T)
    np.testing.assert_allclose(F, np.broadcast_to(np.eye(3) + A, F.shape), rtol=0, atol=1e-10)


def test_listed_surface_displacements_of_a_linear_field_are_reproduced_at_the_nodes():
    """The loaded nodes' displacements come from a weighted linear fit to the nearest listed points: a linear field
    listed on a curved surface (a 2D arc, a 3D spherical cap, points irregular) is reproduced at nodes between them
    (to 1e-6 mm: a few points' normal spread is a thousandth of their spread along the surface); on a flat face
    it is exact in the face and constant along the normal; any field is exact at a listed point."""
    from fuzzy_mtled.preprocessing.boundary import surface_displacements

    rng = np.random.default_rng(3)
    for d in (2, 3):
        G, c = rng.normal(0.0, 0.03, (d, d)), rng.normal(0.0, 0.5, d)
        if d == 2:
            t = rng.uniform(0.0, 1.2, (2, 200))
            P, X = (20.0 * np.stack([np.cos(t), np.sin(t)], axis=-1))
        else:
            a, b = rng.uniform(0.0, 0.6, (2, 2, 3000))
            P, X = 30.0 * np.stack([np.sin(a) * np.cos(b), np.sin(a) * np.sin(b), np.cos(a)], axis=-1)
        X = X[:40]
        ld = surface_displacements(X, np.ones(len(X), bool), P, P @ G.T + c, 2.0)
        assert ld.loaded.all()
        np.testing.assert_allclose(ld.prescribed, X @ G.T + c, atol=1e-6)
    # a flat face z = 0 (3D), nodes 0.2 mm off it: the in-face variation, none along the normal
    g = np.stack(np.meshgrid(np.arange(-5.0, 5.1, 0.5), np.arange(-5.0, 5.1, 0.5), indexing="ij"), -1).reshape(-1, 2)
    P = np.concatenate([g, np.zeros((len(g), 1))], axis=1)
    G = np.array([[0.01, 0.02, 0.03], [0.0, -0.02, 0.04], [0.05, 0.0, -0.01]])
    X = np.array([[0.3, 0.1, -0.2], [-1.2, 2.7, 0.2]])
    ld = surface_displacements(X, np.ones(2, bool), P, P @ G.T, 1.0)
    np.testing.assert_allclose(ld.prescribed, (X * [1.0, 1.0, 0.0]) @ G.T, atol=1e-12)
    # at a listed point, any field
    V = rng.normal(size=P.shape)
    ld = surface_displacements(P[[7, 100]], np.ones(2, bool), P, V, 1.0)
    np.testing.assert_allclose(ld.prescribed, V[[7, 100]], atol=1e-9)
    # a single listed point: its displacement, at the nodes within match_distance of it
    ld = surface_displacements(P[:3], np.ones(3, bool), P[:1], V[:1], 0.6)
    np.testing.assert_array_equal(ld.loaded, [True, True, False])
    np.testing.assert_allclose(ld.prescribed[:2], V[[0, 0]], atol=1e-12)


def test_craniotomy_does_not_move_with_the_node_spacing():
    """The craniotomy's centre on the surface is the boundary-face centre nearest the case's centre, so a
    refinement of the nodes loads the same profile: at every loaded node the enforced displacement is the
    profile at its distance from that one centre (with the nearest surface *node* as centre, the verify case
    2 centre moved 2.2 mm between 3 and 1.5 mm nodes, ~1 mm of enforced displacement)."""
    from fuzzy_mtled.preprocessing.boundary import craniotomy_profile
    from tests.models import block_model

    centre = np.array([13.7, 26.0])  # off every node, above the top face (voxels 1 mm)
    loading = {"type": "craniotomy", "centre": centre, "radius": 8.0, "depth": 3.0}
    centres = []
    for h in (3.0, 2.0, 1.5):
        m = block_model(shape=(30, 20, 0), spacing=1.0, node_spacing=h, cell_size=2 * h / 3, loading=loading)
        ld = m.loading
        centres.append(ld.centre)
        s = np.linalg.norm(m.nodes[ld.loaded] - ld.centre, axis=1)
        np.testing.assert_allclose(np.linalg.norm(ld.prescribed[ld.loaded], axis=1), craniotomy_profile(s, 8.0, 3.0),
                                   rtol=1e-12)
    np.testing.assert_allclose(centres, [centres[0]] * 3, atol=1e-12)
    # on the surface, within half a voxel of straight below the given centre
    assert abs(centres[0][0] - centre[0]) <= 0.5 and abs(m.domain.signed_distance(centres[0][None])[0]) < 0.01


def test_a_freesurfer_mgz_reads_as_the_same_nifti(tmp_path):
    """FreeSurfer's .mgz (through nibabel) gives the same grid, data, orientation and affine as a NIfTI of it."""
    import nibabel as nib

    from fuzzy_mtled.preprocessing.image import load_image

    A = np.diag([-2.0, 2.0, 2.5, 1.0])
    A[:3, 3] = [30.0, -20.0, -10.0]  # stored LAS, as scanners often write it
    a = np.random.default_rng(0).random((10, 12, 14)).astype(np.float32)
    nib.save(nib.MGHImage(a, A), str(tmp_path / "t1.mgz"))
    nib.save(nib.Nifti1Image(a, A), str(tmp_path / "t1.nii.gz"))
    m, n = load_image(str(tmp_path / "t1.mgz")), load_image(str(tmp_path / "t1.nii.gz"))
    np.testing.assert_array_equal(m.data, n.data)
    np.testing.assert_allclose(m.spacing, [2.0, 2.0, 2.5])
    np.testing.assert_allclose(m.affine, n.affine)
    np.testing.assert_allclose(m.output_affine, A)
    assert m.axes == n.axes == "LAS"
    np.testing.assert_array_equal(m.to_input(m.data), a)


@pytest.mark.parametrize("order", [(0, 1, 2), (1, 0, 2), (2, 0, 1)])
def test_from_input_undoes_to_input_for_flipped_and_permuted_files(tmp_path, order):
    """A NIfTI stored with its axes flipped and permuted: the file's array comes back to the canonical grid the
    model uses (from_input), and goes out again to the file's voxel order (to_input)."""
    import nibabel as nib

    from fuzzy_mtled.preprocessing.image import load_image

    A = np.zeros((4, 4))
    A[[0, 1, 2], list(order)] = [-2.0, 2.0, 2.5]  # world axis k along the file's axis order[k]; x flipped
    A[:3, 3], A[3, 3] = [30.0, -20.0, -10.0], 1.0
    a = np.random.default_rng(0).random((10, 12, 14)).astype(np.float32)
    nib.save(nib.Nifti1Image(a, A), str(tmp_path / "t1.nii.gz"))
    m = load_image(str(tmp_path / "t1.nii.gz"))
    np.testing.assert_array_equal(m.from_input(a), m.data)
    np.testing.assert_array_equal(m.to_input(m.from_input(a)), a)
    field = np.random.default_rng(1).random(a.shape + (3,))
    np.testing.assert_array_equal(m.to_input(m.from_input(field)), field)


def test_an_nrrd_in_lps_reads_as_the_same_nifti(tmp_path):
    """NRRD as 3D Slicer writes it (LPS space, space directions and origin) gives the grid, data, orientation
    and RAS affine of the NIfTI of the same image."""
    import nibabel as nib
    import nrrd

    from fuzzy_mtled.preprocessing.image import load_image

    A = np.diag([-2.0, 2.0, 2.5, 1.0])
    A[:3, 3] = [30.0, -20.0, -10.0]  # RAS world: x runs toward the left
    a = np.random.default_rng(1).random((10, 12, 14)).astype(np.float32)
    nib.save(nib.Nifti1Image(a, A), str(tmp_path / "t1.nii.gz"))
    lps = np.diag([-1.0, -1.0, 1.0])
    nrrd.write(str(tmp_path / "t1.nrrd"), a, {"space": "left-posterior-superior",
                                              "space directions": (lps @ A[:3, :3]).T, "space origin": lps @ A[:3, 3]})
    r, n = load_image(str(tmp_path / "t1.nrrd")), load_image(str(tmp_path / "t1.nii.gz"))
    np.testing.assert_array_equal(r.data, n.data)
    np.testing.assert_allclose(r.affine, n.affine)
    np.testing.assert_allclose(r.output_affine, A)
    assert r.axes == n.axes == "LAS"
