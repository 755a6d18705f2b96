"""docs/stages.png from out/demo-stages/result.h5 (run after `mtled demo --stages`): the |u| map after the craniotomy,
after the resection (the cavity black) and after the retraction (the blade in white), and the slice warped to the
last stage, one colour scale for the maps."""
import h5py
import numpy as np
from PIL import Image

from fuzzy_mtled.app.recording import colormap, display_slice

with h5py.File("out/demo-stages/result.h5") as f:
    fields = [f[f"stages/{k}/field/displacement"][()] for k in (0, 1, 2)]
    warped = f["field/warped_image"][()]
    affine = f["field"].attrs["affine"]
    centre, frame, size = (f[f"stages/2/blade/{key}"][()] for key in ("centre", "frame", "size"))
mags = [np.linalg.norm(u, axis=-1) for u in fields]
top = max(np.nanmax(m) for m in mags)
# the blade's voxels: the centres inside its box at the end of its path
ij = np.indices(mags[0].shape).reshape(2, -1).T
world = ij @ affine[:2, :2].T + affine[:2, 3]
blade = (np.abs((world - centre) @ frame.T) <= size / 2).all(axis=1).reshape(mags[0].shape)
panels = []
for k, mag in enumerate(mags):
    rgb = colormap(np.nan_to_num(mag).ravel(), top).reshape(mag.shape + (3,))
    rgb[~np.isfinite(mag)] = 0
    if k == 2:
        rgb[blade] = 255
    panels.append(display_slice(rgb, 2))
grey = np.repeat((np.clip(warped / np.percentile(warped, 99.5), 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
panels.append(display_slice(grey, 2))
h, w = panels[0].shape[:2]
Image.fromarray(np.concatenate(panels, axis=1)).resize((4 * 2 * w, 2 * h)).save("docs/stages.png")
print("peak |u| mm per stage", [round(float(np.nanmax(m)), 3) for m in mags])
