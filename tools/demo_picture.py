"""docs/demo.png from out/demo/result.h5: preoperative slice, |u| map, warped slice (run after `make demo`)."""
import h5py
import numpy as np
from PIL import Image

from fuzzy_mtled.app.recording import colormap, display_slice

with h5py.File("out/demo/result.h5") as f:
    u = f["field/displacement"][()]
    warped = f["field/warped_image"][()]
import nibabel as nib

pre = np.asarray(nib.load("app/data/mni_axial_tumour.nii.gz").dataobj, float)[:, :, 0]
mag = np.linalg.norm(u, axis=-1)
inside = np.isfinite(mag)
rgb = colormap(np.nan_to_num(mag).ravel(), np.nanmax(mag)).reshape(mag.shape + (3,))
rgb[~inside] = 0
grey = lambda a: np.repeat((np.clip(a / np.percentile(a, 99.5), 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
panels = [display_slice(grey(pre), 2), display_slice(rgb, 2), display_slice(grey(warped), 2)]
Image.fromarray(np.concatenate(panels, axis=1)).resize((3 * 2 * pre.shape[0], 2 * pre.shape[1])).save("docs/demo.png")
print("peak |u| mm", np.nanmax(mag))
