"""docs/uncertainty.png from a 2D Monte Carlo sweep's summary.h5: mean and standard deviation of |u| per voxel.

    mtled sweep app/data/demo.toml --sample materials.tumour.E=lognormal:6000:0.5 \
        --sample materials.grey-matter.E=lognormal:3000:0.3 --sample materials.white-matter.E=lognormal:3000:0.3 \
        --samples 20 --seed 1 --out out/demo-mc
    python tools/uncertainty_picture.py out/demo-mc
"""
import sys

import h5py
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from fuzzy_mtled.app.recording import display_slice  # noqa: E402

folder = sys.argv[1] if len(sys.argv) > 1 else "out/demo-mc"
with h5py.File(f"{folder}/summary.h5") as f:
    mean, std, n = f["magnitude/mean"][()], f["magnitude/std"][()], int(f.attrs["converged_runs"])
fig, axes = plt.subplots(1, 2, figsize=(8, 4.2), constrained_layout=True)
for ax, a, title in ((axes[0], mean, f"mean |u| over {n} runs [mm]"), (axes[1], std, "standard deviation of |u| [mm]")):
    im = ax.imshow(display_slice(a, 2), cmap="turbo")
    ax.set_title(title, fontsize=10)
    ax.axis("off")
    fig.colorbar(im, ax=ax, shrink=0.8)
fig.savefig("docs/uncertainty.png", dpi=110)
print("peak mean", np.nanmax(mean), "peak std", np.nanmax(std))
