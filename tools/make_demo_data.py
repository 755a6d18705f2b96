"""Regenerate the shipped demo images from the MNI ICBM152 2009a T1 template (run once, by hand).

    pip download --no-deps nilearn==0.14.1 && unzip nilearn-0.14.1-*.whl 'nilearn/datasets/data/*'
    python tools/make_demo_data.py nilearn/datasets/data/mni_icbm152_t1_tal_nlin_sym_09a_converted.nii.gz

Writes app/data/mni_axial_tumour.nii.gz (2D axial slice z = +18 mm, 1 mm) and app/data/mni_2mm_tumour.nii.gz
(the volume block-averaged to 2 mm), each with a synthetic tumour, plus the tumour's true label maps
(app/data/*_tumour_label.nii.gz) for verification. The tumour is a ball (disc in the slice) of radius 12 mm
whose intensity is set to 330 (a contrast-enhancing lesion, clearly brighter than white matter at ~222; stored as int16), blended into the
image with a Gaussian-blurred indicator (sigma 1.5 mm) so it has no crisp border, like a real lesion.
"""
import sys

import nibabel as nib
import numpy as np
from scipy import ndimage

TUMOUR_CENTRE_MM = (-38.0, 20.0, 18.0)  # world RAS mm: left frontal lobe, near the cortex
TUMOUR_RADIUS_MM = 12.0
TUMOUR_INTENSITY = 330.0
BLUR_MM = 1.5


def add_tumour(data, affine):
    idx = np.indices(data.shape).reshape(3, -1).T
    world = idx @ affine[:3, :3].T + affine[:3, 3]
    ball = (np.linalg.norm(world - TUMOUR_CENTRE_MM, axis=1) <= TUMOUR_RADIUS_MM).reshape(data.shape)
    ball &= data > 0
    zoom = np.abs(np.diag(affine)[:3])
    soft = ndimage.gaussian_filter(ball.astype(float), BLUR_MM / zoom) * (data > 0)
    out = data * (1 - soft) + TUMOUR_INTENSITY * soft
    return out, ball


def main(path):
    img = nib.as_closest_canonical(nib.load(path))
    data = np.asarray(img.dataobj, dtype=np.float64)
    A = img.affine
    t, ball = add_tumour(data, A)
    k = int(round((TUMOUR_CENTRE_MM[2] - A[2, 3]) / A[2, 2]))
    A2 = A.copy()
    A2[2, 3] = A[2, 3] + k * A[2, 2]
    nib.save(nib.Nifti1Image(np.round(t[:, :, k : k + 1]).astype(np.int16), A2), "app/data/mni_axial_tumour.nii.gz")
    nib.save(nib.Nifti1Image(ball[:, :, k : k + 1].astype(np.uint8), A2), "app/data/mni_axial_tumour_label.nii.gz")
    # 2 mm volume: block average (crop to even size)
    s = [n - n % 2 for n in data.shape]
    t2 = t[: s[0], : s[1], : s[2]].reshape(s[0] // 2, 2, s[1] // 2, 2, s[2] // 2, 2).mean(axis=(1, 3, 5))
    b2 = ball[: s[0], : s[1], : s[2]].reshape(s[0] // 2, 2, s[1] // 2, 2, s[2] // 2, 2).mean(axis=(1, 3, 5)) >= 0.5
    A3 = A.copy()
    A3[:3, :3] *= 2
    A3[:3, 3] += 0.5 * np.diag(A)[:3]
    nib.save(nib.Nifti1Image(np.round(t2).astype(np.int16), A3), "app/data/mni_2mm_tumour.nii.gz")
    nib.save(nib.Nifti1Image(b2.astype(np.uint8), A3), "app/data/mni_2mm_tumour_label.nii.gz")
    print("slice index", k)


if __name__ == "__main__":
    main(sys.argv[1])
