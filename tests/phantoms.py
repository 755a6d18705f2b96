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
