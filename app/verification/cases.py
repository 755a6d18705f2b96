"""The verification cases (paper §5, Figure 8): a brain image whose true labels are known.

The brain outline and the ventricles come from the demo's MNI ICBM152 axial slice (z = +18 mm); a
synthetic tumour is placed in three places, with the paper's three loading depths. The "MRI" is rendered
from those true labels (T1-like contrast: dark ventricles, bright enhancing tumour), then blurred by a
Gaussian point-spread function and given Rician noise, so the fuzzy classification sees partial volumes
and noise the way it would on a scan. The finite-element model uses the true labels (a perfect hard
segmentation); the mesh-free model sees only the image (and the brain mask, which both models share so
that they solve on the same domain).
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np
from scipy import ndimage

from preprocessing.mask import compute_mask

PARENCHYMA, VENTRICLES, TUMOUR = 1, 2, 3
LABEL_NAMES = {PARENCHYMA: "parenchyma", VENTRICLES: "ventricles", TUMOUR: "tumour"}
# rendered intensity per label (arbitrary units, T1-like with contrast)
INTENSITY = {PARENCHYMA: 550.0, VENTRICLES: 120.0, TUMOUR: 1000.0}
PSF_SIGMA_MM = 1.0  # mm, the rendered image's Gaussian point-spread function
# The mesh-free cases' discretisation and classification (README, Verification: the convergence table).
# The nodes must be fine enough for their MLS supports (2 x the spacing) to resolve the lateral ventricles,
# 3-8 mm wide, which the craniotomy collapses: at DESIGN's 3 mm nodes the 10 Pa ventricles take 0.78 of the FE
# model's area change and the difference is 0.095-0.123 mm. 1.3 mm is the coarsest spacing measured at which all
# three cases met the paper's bars (1.35 mm: case 2 0.051 mm; 1.2 mm: cases 1 and 3 needed 2100 and 2350 steps
# before session 10's time step and contact projection; now 1275 on case 1, and no more accurate).
# Cells of one voxel (1.7 points per node). FCM fuzziness 1.5 instead of the usual 2: the paper's eq. 10 gives no
# exponent, and with m = 2 eq. 12's blend of partial memberships leaves the ventricles stiffer than the voxels the
# FCM assigns to them (0.060 against 0.043 mm at 1.5 mm nodes, case 1); m = 1.3 is no better (case 2: 0.054 mm).
NODE_SPACING_MM = 1.3
CELL_SIZE_MM = 1.0
FUZZINESS = 1.5


@dataclass(frozen=True)
class CaseSpec:
    name: str
    tumour_centre: tuple  # (2,) mm, world (RAS) coordinates in the slice
    tumour_radius: float  # mm
    depth: float  # mm, peak enforced craniotomy displacement (the paper's Table II loading)
    radius: float = 25.0  # mm, craniotomy radius


# Tumours in three places (left frontal, right parietal, left frontal pole), loaded with the
# paper's three depths (Table II: 5.75, 7.38 and 4.87 mm).
CASES = (
    CaseSpec("case1", (-38.0, 20.0), 12.0, 5.75),
    CaseSpec("case2", (40.0, -45.0), 11.0, 7.38),
    CaseSpec("case3", (-22.0, 48.0), 13.0, 4.87),
)


@dataclass(frozen=True)
class Truth:
    labels: np.ndarray  # (nx, ny) int64: 0 outside, 1 parenchyma, 2 ventricles, 3 tumour
    image: np.ndarray  # (nx, ny) float32, the rendered, blurred, noisy image
    spacing: np.ndarray  # (2,) mm
    origin: np.ndarray  # (2,) mm, centre of voxel 0
    affine: np.ndarray  # (4, 4), NIfTI affine (the MNI slice's)
    craniotomy_centre: np.ndarray  # (2,) mm, the point of the brain surface nearest the tumour

    @property
    def mask(self) -> np.ndarray:
        return self.labels > 0


def _mni_slice():
    import nibabel as nib

    img = nib.load(str(resources.files("app") / "data" / "mni_axial_tumour.nii.gz"))
    lab = nib.load(str(resources.files("app") / "data" / "mni_axial_tumour_label.nii.gz"))
    data = np.asarray(img.dataobj, dtype=np.float64).squeeze()
    tumour = np.asarray(lab.dataobj).squeeze() > 0
    return data, tumour, img.affine


def anatomy(csf_fraction: float = 0.3, min_voxels: int = 30, band: int = 4):
    """(mask, ventricles, affine) from the MNI slice. Ventricles: voxels darker than ``csf_fraction`` x the
    99th percentile of the brain, in connected pieces of at least ``min_voxels`` that stay ``band`` voxels
    away from the brain surface (the lateral ventricles, not sulcal CSF). The demo's own tumour is painted
    over with the surrounding tissue first."""
    data, demo_tumour, affine = _mni_slice()
    mask = compute_mask(data)
    x = data / np.percentile(data[mask], 99.0)
    csf = mask & (x < csf_fraction) & ~demo_tumour
    lab, n = ndimage.label(csf)
    sizes = ndimage.sum(csf, lab, np.arange(1, n + 1))
    near_surface = ndimage.maximum(mask & ~ndimage.binary_erosion(mask, iterations=band), lab, np.arange(1, n + 1))
    keep = [i + 1 for i in range(n) if sizes[i] >= min_voxels and not near_surface[i]]
    ventricles = ndimage.binary_fill_holes(np.isin(lab, keep))
    return mask, ventricles, affine


def make_truth(spec: CaseSpec, psf_sigma_mm: float = PSF_SIGMA_MM, noise: float = 0.03, seed: int = 0) -> Truth:
    """True labels and the rendered image for ``spec``. ``noise`` is the Rician noise level as a fraction
    of the parenchyma intensity; the blur is a Gaussian PSF of ``psf_sigma_mm``."""
    mask, ventricles, affine = anatomy()
    spacing = np.abs(np.diag(affine)[:2]).astype(np.float64)
    origin = affine[:2, 3].astype(np.float64)
    X = origin + np.indices(mask.shape).transpose(1, 2, 0) * spacing
    ball = np.linalg.norm(X - np.asarray(spec.tumour_centre), axis=-1) <= spec.tumour_radius
    labels = np.where(mask, PARENCHYMA, 0)
    labels[mask & ventricles] = VENTRICLES
    labels[mask & ball] = TUMOUR
    if not (ball & mask).sum() == ball.sum():
        raise ValueError(f"{spec.name}: the tumour leaves the brain")
    clean = np.zeros(mask.shape)
    for k, v in INTENSITY.items():
        clean[labels == k] = v
    # the PSF mixes the tissues inside the brain (normalised convolution over the mask): blurring the black
    # outside in as well would darken a rim along the whole brain surface, which the classification reads as
    # partly ventricle (soft), a layer the true labels and the FE model do not have (session 7: at 1.5 mm
    # nodes it doubled the difference, 0.062 -> 0.124 mm)
    s = psf_sigma_mm / spacing
    inside = mask.astype(np.float64)
    blurred = np.where(mask, ndimage.gaussian_filter(clean * inside, s) / np.maximum(ndimage.gaussian_filter(inside, s), 1e-12), 0.0)
    rng = np.random.default_rng(seed)
    s = noise * INTENSITY[PARENCHYMA]
    image = np.hypot(blurred + s * rng.standard_normal(mask.shape), s * rng.standard_normal(mask.shape))
    # craniotomy over the tumour: the brain-surface point nearest the tumour centre
    from preprocessing.domain import boundary_points, make_domain

    faces, _ = boundary_points(make_domain(mask, spacing, origin))
    centre = faces[np.argmin(np.linalg.norm(faces - np.asarray(spec.tumour_centre), axis=1))]
    return Truth(labels=labels.astype(np.int64), image=image.astype(np.float32), spacing=spacing, origin=origin, affine=affine,
                 craniotomy_centre=centre)


def case_toml(spec: CaseSpec, truth: Truth, init) -> str:
    """The mesh-free case file for ``spec`` (image.nii.gz and mask.nii.gz beside it); ``init`` the initial
    centroids (normalised intensity) of ventricles, parenchyma, tumour."""
    c = truth.craniotomy_centre
    return f"""# mtled verify: {spec.name}. Rendered from known labels (see app/verification/cases.py).
[image]
path = "image.nii.gz"
mask = "mask.nii.gz"

[classes]
names = ["ventricles", "parenchyma", "tumour"]
init = [{init[0]:.4f}, {init[1]:.4f}, {init[2]:.4f}]
fuzziness = {FUZZINESS}   # crisper than the usual 2 (app/verification/cases.py)

[materials]
parenchyma = {{ E = 3000.0, nu = 0.49 }}
ventricles = {{ E = 10.0, nu = 0.1 }}
tumour     = {{ E = 6000.0, nu = 0.49 }}
density = 1000.0

[discretisation]
node_spacing = {NODE_SPACING_MM}   # fine enough for the narrow ventricles (app/verification/cases.py)
cell_size = {CELL_SIZE_MM}      # one voxel: 1.7 integration points per node (README, Known limitations)

[loading]
type = "craniotomy"
centre = [{c[0]:.3f}, {c[1]:.3f}]
radius = {spec.radius}
depth = {spec.depth}
"""
