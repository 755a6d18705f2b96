"""Image input: NIfTI and FreeSurfer MGH (``.mgz``; both through nibabel), NRRD (3D Slicer's default, through
pynrrd), ``.npy`` and HDF5 arrays, 2D images and 2D slices of volumes.

Everything downstream works on an axis-aligned grid: voxel ``i`` has its centre at world position
``origin + spacing * i`` [mm]. NIfTI images are reoriented to the closest canonical (RAS+) orientation
first, so a flipped or permuted affine gives the same world-space model; :meth:`Image.to_input` takes a
result back to the file's own voxel order, whose affine is ``Image.input_affine``: outputs are never
reoriented. Oblique affines are refused (a rotated grid would need resampling, which changes the data).
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import numpy as np

from .errors import InputError


@dataclass(frozen=True)
class Image:
    """A scalar image on an axis-aligned grid (d = 2 or 3)."""

    data: np.ndarray  # (*shape,) float64, intensity, arbitrary unit
    spacing: np.ndarray  # (d,) float64, mm, voxel size
    origin: np.ndarray  # (d,) float64, mm, world position of voxel (0, ..., 0)'s centre
    affine: np.ndarray  # (d+1, d+1) float64, canonical voxel index -> world mm (diagonal here)
    path: str  # where it came from, for messages
    input_affine: np.ndarray | None = None  # (4, 4) float64, the NIfTI file's own voxel index -> world mm; None: affine
    to_input_ornt: np.ndarray | None = None  # (3, 2) nibabel orientation, canonical -> the file's voxel order; None: same
    axes: str = ""  # the file's voxel axes ("LAS", ...; "xy"/"xyz" for arrays, whose axes are the world's)

    @property
    def dim(self) -> int:
        return self.data.ndim

    @property
    def output_affine(self) -> np.ndarray:
        """The affine the outputs carry: the file's own (NIfTI) or the array grid's."""
        return self.affine if self.input_affine is None else self.input_affine

    def to_input(self, a: np.ndarray, lead: int = 0) -> np.ndarray:
        """``a`` (lead axes, *shape, components...) on the canonical grid -> the same values in the file's own
        voxel order (the grid of ``input_affine``). World vectors (displacements in mm) are unchanged: only the
        voxels move."""
        if self.to_input_ornt is None:
            return a
        from nibabel.orientations import apply_orientation

        a = np.moveaxis(np.asarray(a), list(range(lead)), list(range(-lead, 0))) if lead else np.asarray(a)
        if self.dim == 2:  # the third, singleton axis the reader added
            out = apply_orientation(a[:, :, None], self.to_input_ornt)[:, :, 0]
        else:
            out = apply_orientation(a, self.to_input_ornt)
        return np.moveaxis(out, list(range(-lead, 0)), list(range(lead))) if lead else out

    def from_input(self, a: np.ndarray) -> np.ndarray:
        """The inverse of :meth:`to_input` (no lead axes): ``a`` (*file's shape, components...) in the file's
        voxel order -> the canonical grid."""
        if self.to_input_ornt is None:
            return a
        from nibabel.orientations import apply_orientation

        # to_input_ornt sends canonical axis i to the file's axis T[i, 0], flipped where T[i, 1] = -1: the inverse
        # sends the file's axis T[i, 0] back to i with the same flip
        T = np.asarray(self.to_input_ornt)
        back = np.zeros_like(T, dtype=float)
        for i, (axis, flip) in enumerate(T):
            back[int(axis)] = (i, flip)
        a = np.asarray(a)
        if self.dim == 2:
            return apply_orientation(a[:, :, None], back)[:, :, 0]
        return apply_orientation(a, back)

    def voxel_centres(self) -> np.ndarray:
        """(n_voxels, d) float64 mm: every voxel centre, C order."""
        idx = np.indices(self.data.shape).reshape(self.dim, -1).T
        return self.origin + idx * self.spacing


def _raw_zooms(path, img) -> np.ndarray:
    """Voxel sizes as stored in the file (nibabel's loaded header has already replaced zeros by 1)."""
    import nibabel as nib

    n = min(img.ndim, 3)
    try:
        with nib.openers.ImageOpener(path) as f:
            hdr = type(img.header).from_fileobj(f, check=False)
        return np.asarray(hdr["pixdim"][1 : 1 + n], dtype=np.float64)
    except Exception:  # another header flavour: trust the loaded one
        return np.asarray(img.header.get_zooms()[:n], dtype=np.float64)


_SPACES = {"right-anterior-superior": 1.0, "ras": 1.0, "left-posterior-superior": -1.0, "lps": -1.0}


def _nrrd_image(path: str):
    """An NRRD file (3D Slicer's default) as a nibabel image in RAS world mm, and its voxel sizes: the affine
    from ``space directions`` / ``space origin`` (LPS spaces have x and y negated), or ``spacings``."""
    import nibabel as nib
    import nrrd

    data, hdr = nrrd.read(path)
    d = data.ndim
    if "space directions" in hdr and hdr["space directions"] is not None:
        space = str(hdr.get("space", "right-anterior-superior")).lower()
        if space not in _SPACES:
            raise InputError(f"{path}: NRRD space {space!r} is not supported (use RAS or LPS)")
        D = np.asarray(hdr["space directions"], dtype=np.float64)  # row a: axis a's step in world mm
        if D.shape != (d, 3) or not np.all(np.isfinite(D)):
            raise InputError(f"{path}: NRRD space directions {D.tolist()} do not describe a {d}D scalar image in 3D space")
        origin = np.asarray(hdr.get("space origin", np.zeros(3)), dtype=np.float64)
        A = np.eye(4)
        A[:3, :d] = D.T
        A[:3, 3] = origin
        if d == 2:
            A[2, 2] = 1.0
        A[:2] *= _SPACES[space]  # LPS -> RAS
    else:
        sp = np.asarray(hdr.get("spacings", np.ones(d)), dtype=np.float64)
        A = np.eye(4)
        A[range(d), range(d)] = sp
    zooms = np.linalg.norm(A[:3, :d], axis=0)
    return nib.Nifti1Image(np.asarray(data), A), zooms


def _nifti(path: str, slice_axis: int | None, slice_index: int | None):
    import nibabel as nib

    quiet = logging.getLogger("nibabel")  # header fixes are logged to stderr; we report them as errors instead
    level = quiet.level
    quiet.setLevel(logging.CRITICAL)
    try:
        if path.lower().endswith((".nrrd", ".nhdr")):
            img, zooms = _nrrd_image(path)
        else:
            img = nib.load(path)
            zooms = _raw_zooms(path, img)
        if img.ndim == 2:  # nibabel keeps 2D images; give them a third axis to reorient
            img = nib.Nifti1Image(np.asarray(img.dataobj)[..., None], img.affine, img.header)
        own = np.asarray(img.affine, dtype=np.float64)
        img = nib.as_closest_canonical(img)
        data = np.asarray(img.dataobj, dtype=np.float64)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except InputError:
        raise
    except Exception as exc:  # nibabel raises many types for truncated/garbled files
        kind = "NRRD" if path.lower().endswith((".nrrd", ".nhdr")) else "NIfTI"
        raise InputError(f"{path}: cannot read {kind} image ({type(exc).__name__}: {exc})".splitlines()[0]) from None
    finally:
        quiet.setLevel(level)
    if not np.all(np.isfinite(zooms) & (zooms > 0)):  # nibabel would silently replace 0 by 1
        raise InputError(f"{path}: voxel spacing (pixdim) {zooms.tolist()} must be positive")
    while data.ndim > 3 and data.shape[-1] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise InputError(f"{path}: expected a 2D or 3D image, got shape {data.shape}")
    A = np.asarray(img.affine, dtype=np.float64)
    R = A[:3, :3]
    if np.abs(R - np.diag(np.diag(R))).max() > 1e-6 * np.abs(np.diag(R)).max():
        raise InputError(f"{path}: oblique affine (rotated voxel grid) is not supported; resample to an axis-aligned grid")
    spacing = np.diag(R).copy()
    origin = A[:3, 3].copy()
    back = _to_input_ornt(own)
    if slice_axis is not None:  # a slice is a new 2D image: it is written in the canonical orientation
        data, spacing, origin = _take_slice(path, data, spacing, origin, slice_axis, slice_index)
        own, back = None, None
    elif data.shape[2] == 1:
        data, spacing, origin = data[:, :, 0], spacing[:2], origin[:2]
        if back is not None and int(back[2, 0]) != 2:  # the singleton axis moved: no 2D order to go back to
            own, back = None, None
    return data, spacing, origin, own, back


def _to_input_ornt(affine: np.ndarray):
    """The nibabel orientation from the canonical (RAS+) grid back to the voxel order of ``affine``; None if they
    are the same."""
    from nibabel.orientations import axcodes2ornt, io_orientation, ornt_transform

    ornt = io_orientation(affine)
    back = ornt_transform(axcodes2ornt(("R", "A", "S")), ornt)
    return None if np.array_equal(back, [[0, 1], [1, 1], [2, 1]]) else back


def _take_slice(path, data, spacing, origin, axis, index):
    if data.ndim != 3:
        raise InputError(f"{path}: [image] slice needs a 3D volume, got shape {data.shape}")
    if not 0 <= axis < 3:
        raise InputError(f"[image] slice.axis = {axis}: must be 0, 1 or 2")
    if not 0 <= index < data.shape[axis]:
        raise InputError(f"[image] slice.index = {index}: outside 0..{data.shape[axis] - 1} for {path}")
    keep = [a for a in range(3) if a != axis]
    return np.take(data, index, axis=axis), spacing[keep], origin[keep]


def _array(path: str, dataset: str | None) -> np.ndarray:
    ext = path.lower()
    try:
        if ext.endswith(".npy"):
            return np.asarray(np.load(path, allow_pickle=False), dtype=np.float64)
        import h5py

        with h5py.File(path, "r") as f:
            if not dataset:
                raise InputError(f"{path}: HDF5 image needs [image] dataset = \"...\"")
            if dataset not in f:
                raise InputError(f"{path}: no dataset '{dataset}'")
            return np.asarray(f[dataset][()], dtype=np.float64)
    except InputError:
        raise
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except Exception as exc:
        raise InputError(f"{path}: cannot read image ({type(exc).__name__}: {exc})".splitlines()[0]) from None


def load_image(
    path: str,
    spacing=None,
    origin=None,
    slice_axis: int | None = None,
    slice_index: int | None = None,
    dataset: str | None = None,
) -> Image:
    """Read an image into world millimetres.

    ``spacing`` and ``origin`` (mm) apply to ``.npy``/HDF5 arrays only (NIfTI carries its own affine).
    A 2D case is a 2D image or ``slice_axis``/``slice_index`` of a volume.
    """
    if not os.path.exists(path):
        raise InputError(f"{path}: no such file")
    low = path.lower()
    own, back = None, None
    if low.endswith((".nii", ".nii.gz", ".mgz", ".mgh", ".nrrd", ".nhdr")):  # NIfTI, MGH, NRRD: nibabel images
        data, sp, org, own, back = _nifti(path, slice_axis, slice_index)
    elif low.endswith((".npy", ".h5", ".hdf5")):
        data = _array(path, dataset)
        if data.ndim not in (2, 3):
            raise InputError(f"{path}: expected a 2D or 3D array, got shape {data.shape}")
        nd = data.ndim
        sp = np.ones(nd) if spacing is None or len(spacing) == 0 else np.asarray(spacing, dtype=np.float64)
        org = np.zeros(nd) if origin is None or len(origin) == 0 else np.asarray(origin, dtype=np.float64)
        if sp.shape != (nd,) or org.shape != (nd,):
            raise InputError(f"[image] spacing/origin must have {nd} values for {path} (shape {data.shape})")
        if slice_axis is not None:
            data, sp, org = _take_slice(path, data, sp, org, slice_axis, slice_index)
    else:
        raise InputError(f"{path}: unknown image format (use .nii, .nii.gz, .nrrd, .nhdr, .mgz, .mgh, .npy, .h5 or .hdf5)")
    if data.ndim not in (2, 3) or min(data.shape) < 2:
        raise InputError(f"{path}: image shape {data.shape} is not a 2D or 3D image")
    if not np.all(np.isfinite(data)):
        bad = np.argwhere(~np.isfinite(data))[0]
        raise InputError(f"{path}: non-finite voxel value at index {tuple(int(i) for i in bad)}")
    if not np.all(np.isfinite(sp)) or np.any(sp <= 0):
        raise InputError(f"{path}: voxel spacing {sp.tolist()} must be positive")
    d = data.ndim
    affine = np.eye(d + 1)
    affine[:d, :d] = np.diag(sp)
    affine[:d, d] = org
    if own is not None:
        import nibabel as nib

        axes = "".join(nib.aff2axcodes(own))[:d]
    else:
        axes = "xyz"[:d]
    return Image(data=data, spacing=np.asarray(sp, float), origin=np.asarray(org, float), affine=affine, path=path,
                 input_affine=own, to_input_ornt=back, axes=axes)


def load_channel_like(reference: Image, path: str, **kw) -> np.ndarray:
    """Another co-registered channel: same shape and grid as ``reference`` or an error naming ``path``."""
    other = load_image(path, **kw)
    if other.data.shape != reference.data.shape:
        raise InputError(f"{path}: shape {other.data.shape} does not match image shape {reference.data.shape}")
    if not (np.allclose(other.spacing, reference.spacing, atol=1e-4) and np.allclose(other.origin, reference.origin, atol=1e-3)):
        raise InputError(f"{path}: voxel grid (spacing/origin) does not match the image's")
    return other.data
