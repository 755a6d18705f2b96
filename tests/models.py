"""Small models for kernel and physics tests."""
import numpy as np

from fuzzy_mtled.preprocessing import DiscretisationSettings, Materials, build_model, classify
from fuzzy_mtled.preprocessing.image import Image
from tests.phantoms import brain_phantom


def uniform_classification(mask):
    from fuzzy_mtled.preprocessing.model import Classification

    u = np.zeros((1,) + mask.shape)
    u[0][mask] = 1.0
    return Classification(("tissue",), u, np.array([[1.0]]), 0)


def block_model(shape=(15, 10, 0), spacing=2.0, node_spacing=2.0, cell_size=2.0, E=3000.0, nu=0.49, loading=None,
                contact=True, dilatation=2.0, gauss_per_cell=1, check_quadrature=False, surface_fairing=False):
    """A box of shape voxels (3D if shape[2] > 0) with uniform material. The kernel tests compare kernels with the
    NumPy reference on any model, so the quadrature check is off unless ``check_quadrature``. The surface is
    unfaired unless ``surface_fairing``: the closed-form answers on a box need its flat faces (docs/solver.md)."""
    dims = [s for s in shape if s > 0]
    mask = np.ones(dims, bool)
    mask = np.pad(mask, 2)
    d = len(dims)
    im = Image(mask.astype(float), np.full(d, spacing), np.zeros(d), np.eye(d + 1), "block")
    cl = uniform_classification(mask)
    settings = DiscretisationSettings(node_spacing=node_spacing, cell_size=cell_size, gauss_per_cell=gauss_per_cell,
                                      dilatation=dilatation, check_quadrature=check_quadrature, surface_fairing=surface_fairing)
    return build_model(im, mask, cl, Materials([E], [nu]), settings, loading=loading, contact=contact)


def face_loading(model_kw, faces):
    """Surface-displacement loading on whole box faces: faces = {(axis, side): vector}, side 0 low / 1 high."""
    base = block_model(**model_kw)
    X = base.nodes[base.surface]
    lo, hi = base.nodes.min(axis=0), base.nodes.max(axis=0)
    pts, vec = [], []
    for (axis, side), v in faces.items():
        level = lo[axis] if side == 0 else hi[axis]
        on = np.abs(X[:, axis] - level) < 1e-9
        pts.append(X[on])
        vec.append(np.broadcast_to(np.asarray(v, float), X[on].shape))
    return {"type": "surface-displacements", "points": np.concatenate(pts), "vectors": np.concatenate(vec), "match_distance": 1e-6}


def phantom_model(**kw):
    """The 2D brain phantom (70 x 56 px, 1 mm, no noise) as a model: 4 mm nodes, a 3 mm craniotomy; ``kw``
    overrides the node spacing, cell size or loading."""
    img, mask, _ = brain_phantom(shape=(70, 56), noise=0.0)
    im = Image(img, np.ones(2), np.zeros(2), np.eye(3), "phantom")
    cl = classify(im, [], mask, ["parenchyma", "ventricles", "tumour"], [0.5, 0.1, 0.9])
    loading = kw.pop("loading", {"type": "craniotomy", "centre": [60.0, 28.0], "radius": 15.0, "depth": 3.0})
    settings = DiscretisationSettings(**{"node_spacing": 4.0, **kw})
    return build_model(im, mask, cl, Materials([3000, 10, 6000], [0.49, 0.1, 0.49]), settings, loading=loading)
