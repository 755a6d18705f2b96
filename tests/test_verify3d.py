"""`mtled verify --3d`'s FE reference on its own: the 3D neo-Hookean tangent, the tetrahedral mesh of the true
surfaces (one tissue per element, the true volumes), and the quadratic tetrahedra's patch test."""
import numpy as np
import pytest

pytest.importorskip("skfem")
pytest.importorskip("meshpy")
pytest.importorskip("pyamg")

from fuzzy_mtled.app.verification import cases as vc  # noqa: E402
from fuzzy_mtled.app.verification import volume as v  # noqa: E402


def test_the_3d_neo_hookean_tangent_is_the_derivative_of_the_stress():
    """P = dW/dF and A = dP/dF by central differences (h = 1e-6) at random F near I: rtol 1e-6."""
    rng = np.random.default_rng(0)
    F = np.eye(3)[:, :, None] + 0.2 * rng.standard_normal((3, 3, 5))
    mu, kappa = 1000.0, 50000.0
    P, A = v.neo_hookean_stress_tangent_3d(F, mu, kappa)
    h = 1e-6
    for k in range(3):
        for L in range(3):
            dF = np.zeros_like(F)
            dF[k, L] = h
            dW = (v.neo_hookean_energy_3d(F + dF, mu, kappa) - v.neo_hookean_energy_3d(F - dF, mu, kappa)) / (2 * h)
            np.testing.assert_allclose(dW, P[k, L], rtol=1e-6, atol=1e-6 * np.abs(P).max())
            dP = (v.neo_hookean_stress_tangent_3d(F + dF, mu, kappa)[0] - v.neo_hookean_stress_tangent_3d(F - dF, mu, kappa)[0]) / (2 * h)
            np.testing.assert_allclose(dP, A[:, :, k, L], rtol=1e-6, atol=1e-6 * np.abs(A).max())


@pytest.fixture(scope="module")
def coarse_mesh():
    """The phantom meshed with surface edges and element sizes twice the default's."""
    return v.tet_mesh(v.PHANTOM, scale=2.0)


def test_the_tetrahedra_follow_the_true_surfaces(coarse_mesh):
    """Every tetrahedron lies in one tissue (its centroid and its vertices' mean see its label), and with its edges
    curved onto the surfaces each tissue's FE volume is the ellipsoids' within 0.3 % (straight edges: the chords
    leave 0.8 % of the brain out)."""
    mesh = coarse_mesh
    P, T = mesh.points, mesh.tets
    np.testing.assert_array_equal(v.PHANTOM.labels_at(P[T].mean(axis=1)), mesh.label)
    vol = np.einsum("ni,ni->n", np.cross(P[T[:, 1]] - P[T[:, 0]], P[T[:, 2]] - P[T[:, 0]]), P[T[:, 3]] - P[T[:, 0]]) / 6
    assert np.all(vol > 0)
    from skfem import Basis, ElementTetP2

    basis = Basis(v.curved_mesh(mesh, (v.PHANTOM.brain, *v.PHANTOM.ventricles, v.PHANTOM.tumour)), ElementTetP2(), intorder=4)
    curved = np.bincount(mesh.label, weights=basis.dx.sum(axis=1), minlength=4)
    straight = np.bincount(mesh.label, weights=vol, minlength=4)
    for k, V in v.PHANTOM.volumes().items():
        assert abs(curved[k] / V - 1) < 3e-3, (k, curved[k], V)
    assert straight[vc.PARENCHYMA] < (1 - 3e-3) * v.PHANTOM.volumes()[vc.PARENCHYMA]


@pytest.mark.slow
def test_quadratic_tetrahedra_pass_the_patch_test(coarse_mesh):
    """The whole boundary of one uniform material given a homogeneous deformation u = (F - I) X (3 % stretch, 2 %
    shear): on straight-sided tetrahedra the Newton solution is that field at every node to 1e-8 mm (direct linear
    solves). On the curved mesh the quadrature (order 4) of the rational shape-function gradients leaves a residual
    at the exact field, 6e-4 of the reactions at the default mesh and 1.2e-2 at this coarse one (measured)."""
    from scipy.sparse.linalg import spsolve

    F = np.array([[1.03, 0.02, 0.0], [0.0, 0.99, 0.01], [0.0, 0.0, 0.98]])
    fem = v.TetModel(coarse_mesh, np.full(4, 3000.0), np.full(4, 0.49), v.PHANTOM.brain, lambda x: np.ones(len(x), bool),
                     lambda x: x @ (F - np.eye(3)).T)
    assert len(fem.contact) == 0
    fem.linear_solve = lambda K, rhs, free: spsolve(K.tocsc(), rhs)
    sol = fem.solve(load_steps=1)
    np.testing.assert_allclose(sol.displacement, sol.nodes @ (F - np.eye(3)).T, atol=1e-8)


@pytest.mark.parametrize("args, message", [
    (("--case", "case1"), "--case chooses a 2D case"),
    (("--set", "discretisation.node_spacing=-1"), "node_spacing"),
])
def test_verify_3d_refuses_bad_arguments_before_writing(tmp_path, args, message):
    from tests.runner import mtled

    out = tmp_path / "out"
    p = mtled("verify", "--3d", "--out", str(out), *args)
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and err[0].startswith("error:") and message in err[0], p.stderr
    assert not out.exists()


def test_verify_resection_is_a_3d_option(tmp_path):
    from tests.runner import mtled

    out = tmp_path / "out"
    p = mtled("verify", "--resection", "--out", str(out))
    err = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(err) == 1 and "--resection is a --3d option" in err[0], p.stderr
    assert not out.exists()


def test_the_3d_resection_case_removes_exactly_the_true_tumour(tmp_path):
    """verify --3d --resection's case: the craniotomy, then a sphere stage of the true tumour's centre and radius,
    which removes exactly the voxels labelled tumour (those whose centres lie in it)."""
    from fuzzy_mtled.app.case import load_case
    from fuzzy_mtled.app.verification import cases as vc
    from fuzzy_mtled.app.verification.volume import prepare, resection_case_toml
    from fuzzy_mtled.preprocessing.stages import region_in_ellipsoid

    truth, _ = prepare(str(tmp_path))
    path = tmp_path / "resection.toml"
    path.write_text(resection_case_toml(truth))
    case = load_case(str(path))[0]
    assert [st["name"] for st in case["stage"]] == ["craniotomy", "resection"]
    sphere = case["stage"][1]["resection"]["sphere"]
    spacing = np.diag(truth.affine)[:3]
    region = region_in_ellipsoid(truth.labels.shape, spacing, truth.affine[:3, 3], sphere["centre"], [sphere["radius"]] * 3)
    np.testing.assert_array_equal(region, truth.labels == vc.TUMOUR)
