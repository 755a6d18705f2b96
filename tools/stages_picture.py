"""docs/stages.png from out/demo-stages/result.h5 (run after `mtled demo --stages`): the |u| map after the craniotomy,
after the resection (the cavity black), and the slice warped to the last stage, one colour scale for both maps."""
import h5py
import numpy as np
from PIL import Image

from fuzzy_mtled.app.recording import colormap, display_slice

with h5py.File("out/demo-stages/result.h5") as f:
    fields = [f[f"stages/{k}/field/displacement"][()] for k in (0, 1)]
    warped = f["field/warped_image"][()]
mags = [np.linalg.norm(u, axis=-1) for u in fields]
top = max(np.nanmax(m) for m in mags)
panels = []
for mag in mags:
    rgb = colormap(np.nan_to_num(mag).ravel(), top).reshape(mag.shape + (3,))
    rgb[~np.isfinite(mag)] = 0
    panels.append(display_slice(rgb, 2))
grey = np.repeat((np.clip(warped / np.percentile(warped, 99.5), 0, 1) * 255).astype(np.uint8)[..., None], 3, -1)
panels.append(display_slice(grey, 2))
h, w = panels[0].shape[:2]
Image.fromarray(np.concatenate(panels, axis=1)).resize((3 * 2 * w, 2 * h)).save("docs/stages.png")
print("peak |u| mm per stage", [round(float(np.nanmax(m)), 3) for m in mags])
