"""The intracranial mask: from a file, or computed (threshold, largest component, hole filling)."""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from .errors import InputError


def compute_mask(data: np.ndarray, threshold_fraction: float = 0.1) -> np.ndarray:
    """Intracranial mask of a skull-stripped image.

    Voxels above ``threshold_fraction`` x the 99th intensity percentile, the largest connected component
    (face connectivity), with its holes filled (so dark ventricles inside the brain stay in the domain).
    Returns (*shape,) bool.
    """
    hi = np.percentile(data, 99.0)
    if not hi > 0:
        raise InputError("automatic mask: image has no positive intensities; give [image] mask")
    fg = data > threshold_fraction * hi
    labels, n = ndimage.label(fg)
    if n == 0:
        raise InputError("automatic mask is empty; give [image] mask")
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    mask = labels == int(np.argmax(sizes))
    return ndimage.binary_fill_holes(mask)


def check_mask(mask: np.ndarray, shape: tuple, path: str) -> np.ndarray:
    """A mask read from ``path``: same shape as the image and not empty. Returns (*shape,) bool."""
    if mask.shape != tuple(shape):
        raise InputError(f"{path}: mask shape {mask.shape} does not match image shape {tuple(shape)}")
    m = mask > 0.5
    if not m.any():
        raise InputError(f"{path}: mask is empty")
    return m
