"""Synthetic images with known tissue labels, shared by the tests."""
import numpy as np
from scipy import ndimage

INTENSITY = {"parenchyma": 0.5, "ventricles": 0.1, "tumour": 0.9}


def brain_phantom(shape=(80, 64), spacing=1.0, blur=1.0, noise=0.02, seed=0, tumour_centre=(0.45, -0.1)):
    """2D ellipse 'brain' (semi-axes 0.45 / 0.42 of the extent) with two ventricles and a tumour.

    Returns (image, mask, labels) with labels 0 parenchyma, 1 ventricles, 2 tumour (-1 outside)."""
    nx, ny = shape
    x, y = np.meshgrid((np.arange(nx) - (nx - 1) / 2) / nx, (np.arange(ny) - (ny - 1) / 2) / ny, indexing="ij")
    mask = (x / 0.45) ** 2 + (y / 0.42) ** 2 <= 1.0
    labels = np.where(mask, 0, -1)
    vent = (((x + 0.06) / 0.05) ** 2 + (y / 0.16) ** 2 <= 1) | (((x - 0.06) / 0.05) ** 2 + (y / 0.16) ** 2 <= 1)
    labels[vent & mask] = 1
    tx, ty = tumour_centre
    tum = ((x - tx * 0.45 * 0.55) ** 2 + (y - ty) ** 2) <= 0.08**2
    labels[tum & mask] = 2
    img = np.zeros(shape)
    for k, name in enumerate(("parenchyma", "ventricles", "tumour")):
        img[labels == k] = INTENSITY[name]
    img = ndimage.gaussian_filter(img, blur) if blur else img
    rng = np.random.default_rng(seed)
    img = img + noise * rng.standard_normal(shape)
    img[~mask] = 0.0
    return img, mask, labels


CASE3D = """
[image]
path = "vol.nii.gz"

[classes]
names = ["parenchyma", "ventricles"]   # no tumour in this image: a class with no tissue of its own is refused
init = [0.5, 0.1]

[discretisation]
node_spacing = 4.0

[loading]
type = "craniotomy"
centre = [{cx}, {cy}, {cz}]
radius = 12.0
depth = 2.0

[solver]
tolerance = 0.02
max_steps = 6000
"""


def ellipsoid_case(folder, shape=(30, 26, 22)):
    """A small 3D case in ``folder``: ``vol.nii.gz``, an ellipsoid brain (2 mm voxels, origin shifted) with one
    ventricle, and ``case.toml`` (:data:`CASE3D`: 4 mm nodes, a 2 mm craniotomy on the +x pole). Returns
    (shape, affine)."""
    import nibabel as nib

    n = shape
    x, y, z = np.meshgrid(*[(np.arange(k) - (k - 1) / 2) / k for k in n], indexing="ij")
    inside = (x / 0.45) ** 2 + (y / 0.42) ** 2 + (z / 0.4) ** 2 <= 1
    vent = ((x / 0.08) ** 2 + (y / 0.2) ** 2 + (z / 0.15) ** 2) <= 1
    img = np.where(inside, np.where(vent, 0.1, 0.5), 0.0) + 0.01 * np.random.default_rng(1).standard_normal(n) * inside
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    affine[:3, 3] = [-30.0, -26.0, -22.0]
    nib.save(nib.Nifti1Image(img.astype(np.float32), affine), str(folder / "vol.nii.gz"))
    # craniotomy centred on the +x pole of the ellipsoid (world mm)
    top = affine[:3, :3] @ np.array([(n[0] - 1) / 2 + 0.45 * n[0], (n[1] - 1) / 2, (n[2] - 1) / 2]) + affine[:3, 3]
    (folder / "case.toml").write_text(CASE3D.format(cx=top[0], cy=top[1], cz=top[2]))
    return n, affine


def small_tumour_phantom(shape=(64, 72, 56), tumour_radius=4.0, seed=0):
    """A 3D ellipsoid brain (2 mm voxels) whose tissues read 0.45 / 0.95 / 0.70 (parenchyma, ventricles, tumour, a
    T2-like contrast) with a small spherical tumour (``tumour_radius`` voxels: 280 voxels, 0.3 % of the brain, at 4),
    blurred by 0.7 voxel, noise 0.02. Returns (image, mask, labels) with labels 0 parenchyma, 1 ventricles, 2 tumour
    (-1 outside), and the tumour's centre (voxel index)."""
    g = np.meshgrid(*[np.arange(k) - (k - 1) / 2 for k in shape], indexing="ij")
    brain = (g[0] / 28) ** 2 + (g[1] / 32) ** 2 + (g[2] / 24) ** 2 <= 1
    vent = (g[0] / 4) ** 2 + (g[1] / 10) ** 2 + (g[2] / 5) ** 2 <= 1
    centre = np.array([15.0, 10.0, 5.0])
    tum = ((g[0] - centre[0]) ** 2 + (g[1] - centre[1]) ** 2 + (g[2] - centre[2]) ** 2) <= tumour_radius**2
    labels = np.where(brain, 0, -1)
    labels[vent & brain] = 1
    labels[tum & brain] = 2
    img = np.where(brain, np.array([0.45, 0.95, 0.70])[np.maximum(labels, 0)], 0.0)
    img = ndimage.gaussian_filter(img, 0.7) + 0.02 * np.random.default_rng(seed).standard_normal(shape)
    img[~brain] = 0.0
    return img, brain, labels, centre + (np.array(shape) - 1) / 2
