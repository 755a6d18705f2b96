"""The verification cases (paper §5, Figure 8): a brain image whose true anatomy is known.

The true anatomy is a set of smooth curves (geometry.py): the brain outline and the ventricles' walls drawn
from the demo's MNI ICBM152 axial slice (z = +18 mm), and a synthetic tumour disc placed in three places, with
the paper's three loading depths. The "MRI" is rendered from it (T1-like contrast: dark ventricles, bright
enhancing tumour) with the partial volumes of the voxels the curves cross, then blurred by a Gaussian
point-spread function and given Rician noise, so the fuzzy classification sees partial volumes and noise the
way it would on a scan. The brain mask is the true outline at the voxel centres. The finite-element model is
meshed on the true curves (a perfect segmentation of the true geometry); the mesh-free model sees only the
image and the mask.
"""
from __future__ import annotations

from dataclasses import dataclass
from importlib import resources

import numpy as np
from scipy import ndimage

from fuzzy_mtled.preprocessing.mask import compute_mask

PARENCHYMA, VENTRICLES, TUMOUR = 1, 2, 3
LABEL_NAMES = {PARENCHYMA: "parenchyma", VENTRICLES: "ventricles", TUMOUR: "tumour"}
# rendered intensity per label (arbitrary units, T1-like with contrast)
INTENSITY = {PARENCHYMA: 550.0, VENTRICLES: 120.0, TUMOUR: 1000.0}
PSF_SIGMA_MM = 1.0  # mm, the rendered image's Gaussian point-spread function
# The mesh-free cases' discretisation and classification (README, Verification: the convergence table).
# The nodes must be fine enough for their MLS supports (2 x the spacing) to resolve the lateral ventricles,
# 3-8 mm wide, which the craniotomy collapses: at the default 3 mm nodes the 10 Pa ventricles take 0.78 of the FE
# model's area change and the difference is 0.095-0.123 mm. 1.3 mm is the coarsest spacing measured at which all
# three cases met the paper's bars against the FE model of the voxel union (1.35 mm: case 2 0.051 mm).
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
    ventricle_scale: float = 1.0  # the ventricles' walls scaled about their centroids (0.5: a quarter of their area)


# Tumours in three places (left frontal, right parietal, left frontal pole), loaded with the
# paper's three depths (Table II: 5.75, 7.38 and 4.87 mm); case 4: ventricles of a quarter of the area (the
# nearly incompressible parenchyma then takes the load) and a tumour of 5 mm radius (0.5 % of the brain).
CASES = (
    CaseSpec("case1", (-38.0, 20.0), 12.0, 5.75),
    CaseSpec("case2", (40.0, -45.0), 11.0, 7.38),
    CaseSpec("case3", (-22.0, 48.0), 13.0, 4.87),
    CaseSpec("case4", (-45.0, 20.0), 5.0, 5.75, ventricle_scale=0.5),
)


@dataclass(frozen=True)
class Truth:
    labels: np.ndarray  # (nx, ny) int64: 0 outside, 1 parenchyma, 2 ventricles, 3 tumour
    image: np.ndarray  # (nx, ny) float32, the rendered, blurred, noisy image
    spacing: np.ndarray  # (2,) mm
    origin: np.ndarray  # (2,) mm, centre of voxel 0
    affine: np.ndarray  # (4, 4), NIfTI affine (the MNI slice's)
    craniotomy_centre: np.ndarray  # (2,) mm, the point of the true brain outline nearest the tumour
    anatomy: object = None  # geometry.Anatomy, the true curves the labels and the image are sampled from

    @property
    def mask(self) -> np.ndarray:
        return self.labels > 0


def _mni_slice():
    import nibabel as nib

    img = nib.load(str(resources.files("fuzzy_mtled.app") / "data" / "mni_axial_tumour.nii.gz"))
    lab = nib.load(str(resources.files("fuzzy_mtled.app") / "data" / "mni_axial_tumour_label.nii.gz"))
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


def true_anatomy(spec: CaseSpec):
    """The case's true anatomy (geometry.Anatomy): the MNI slice's brain outline and ventricles as smooth curves
    (geometry.smooth_outlines), the tumour a disc."""
    from . import geometry

    mask, ventricles, affine = anatomy()
    spacing = np.abs(np.diag(affine)[:2]).astype(np.float64)
    origin = affine[:2, 3].astype(np.float64)
    brain = geometry.smooth_outlines(mask, spacing, origin, geometry.BRAIN_SMOOTHING_MM, geometry.BRAIN_FOURIER_MM)[0]
    walls = tuple(geometry.smooth_outlines(ventricles, spacing, origin, geometry.VENTRICLE_SMOOTHING_MM, min_area=10.0))
    if spec.ventricle_scale != 1.0:  # about each wall's centroid, resampled to the true curves' chord length
        walls = tuple(geometry.resample_closed(w.mean(axis=0) + spec.ventricle_scale * (w - w.mean(axis=0)), geometry.SEGMENT_MM)
                      for w in walls)
    a = geometry.Anatomy(brain=brain, ventricles=walls, tumour_centre=np.asarray(spec.tumour_centre, float),
                         tumour_radius=float(spec.tumour_radius))
    geometry.check_separated(a, spec.name)  # also: the tumour stays inside the brain
    return a, spacing, origin, affine, mask.shape


def make_truth(spec: CaseSpec, psf_sigma_mm: float = PSF_SIGMA_MM, noise: float = 0.03, seed: int = 0) -> Truth:
    """True anatomy, labels and the rendered image for ``spec``. The labels and the brain mask are the true
    anatomy at the voxel centres; the image is its partial volumes (geometry.PARTIAL_VOLUME_SAMPLES^2 samples per
    voxel), blurred by a Gaussian PSF of ``psf_sigma_mm``, with Rician noise of ``noise`` x the parenchyma
    intensity."""
    from .geometry import PARTIAL_VOLUME_SAMPLES as S

    true, spacing, origin, affine, shape = true_anatomy(spec)
    X = (origin + np.indices(shape).transpose(1, 2, 0) * spacing).reshape(-1, 2)
    labels = true.labels_at(X).reshape(shape)
    mask = labels > 0
    # partial volumes among the tissues: each voxel's intensity is the mean over its samples inside the brain
    offsets = ((np.arange(S) + 0.5) / S - 0.5)
    total, count = np.zeros(len(X)), np.zeros(len(X))
    for dx in offsets:
        for dy in offsets:
            lab = true.labels_at(X + np.array([dx, dy]) * spacing)
            for k, v in INTENSITY.items():
                total += np.where(lab == k, v, 0.0)
            count += lab > 0
    clean = np.where(count > 0, total / np.maximum(count, 1), INTENSITY[PARENCHYMA]).reshape(shape)
    clean[~mask] = 0.0
    # the PSF mixes the tissues inside the brain (normalised convolution over the mask): blurring the black
    # outside in as well would darken a rim along the whole brain surface, which the classification reads as
    # partly ventricle (soft), a layer the true anatomy and the FE model do not have (at 1.5 mm nodes it doubled
    # the difference, 0.062 -> 0.124 mm)
    s = psf_sigma_mm / spacing
    inside = mask.astype(np.float64)
    blurred = np.where(mask, ndimage.gaussian_filter(clean * inside, s) / np.maximum(ndimage.gaussian_filter(inside, s), 1e-12), 0.0)
    rng = np.random.default_rng(seed)
    s = noise * INTENSITY[PARENCHYMA]
    image = np.hypot(blurred + s * rng.standard_normal(mask.shape), s * rng.standard_normal(mask.shape))
    # craniotomy over the tumour: the point of the true brain outline nearest the tumour centre
    centre = true.brain[np.argmin(np.linalg.norm(true.brain - true.tumour_centre, axis=1))]
    return Truth(labels=labels.astype(np.int64), image=image.astype(np.float32), spacing=spacing, origin=origin, affine=affine,
                 craniotomy_centre=centre.copy(), anatomy=true)


MATERIALS_TOML = """[materials]
parenchyma = { E = 3000.0, nu = 0.49 }
ventricles = { E = 10.0, nu = 0.1 }
tumour     = { E = 6000.0, nu = 0.49 }
density = 1000.0"""


def inputs_toml(init) -> str:
    """The case file's [image] (image.nii.gz and mask.nii.gz beside it) and [classes] tables; ``init`` the initial
    centroids (image intensity) of ventricles, parenchyma, tumour."""
    return f"""[image]
path = "image.nii.gz"
mask = "mask.nii.gz"

[classes]
names = ["ventricles", "parenchyma", "tumour"]
init = [{init[0]:.1f}, {init[1]:.1f}, {init[2]:.1f}]   # image intensities"""


def resection_case_toml(spec: CaseSpec, truth: Truth, init) -> str:
    """:func:`case_toml` in two stages: the craniotomy, then the true tumour disc resected (a sphere stage)."""
    text = case_toml(spec, truth, init)
    i = text.index("[loading]")
    c, r = truth.anatomy.tumour_centre, truth.anatomy.tumour_radius
    craniotomy = ", ".join(line.replace(" = ", " = ", 1) for line in text[i:].strip().splitlines()[1:])
    return text[:i] + f"""[[stage]]
name = "craniotomy"
loading = {{ {craniotomy} }}

[[stage]]
name = "resection"
resection = {{ sphere = {{ centre = [{c[0]:.4f}, {c[1]:.4f}], radius = {r} }} }}
"""


def case_toml(spec: CaseSpec, truth: Truth, init) -> str:
    """The mesh-free case file for ``spec`` (image.nii.gz and mask.nii.gz beside it); ``init`` the initial
    centroids (image intensity) of ventricles, parenchyma, tumour."""
    c = truth.craniotomy_centre
    return f"""# mtled verify: {spec.name}. Rendered from known labels (see app/verification/cases.py).
{inputs_toml(init)}
fuzziness = {FUZZINESS}   # crisper than the usual 2 (app/verification/cases.py)

{MATERIALS_TOML}

[discretisation]
node_spacing = {NODE_SPACING_MM}   # fine enough for the narrow ventricles (app/verification/cases.py)
cell_size = {CELL_SIZE_MM}      # one voxel: 1.7 integration points per node (docs/solver.md, Quadrature)

[loading]
type = "craniotomy"
centre = [{c[0]:.3f}, {c[1]:.3f}]
radius = {spec.radius}
depth = {spec.depth}
"""
