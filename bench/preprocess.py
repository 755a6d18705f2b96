"""Preprocessing speed: the 2D demo slice at 3 mm and the 2 mm MNI volume at 4 mm.

    .venv/bin/python bench/preprocess.py
"""
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from fuzzy_mtled.preprocessing import build_model, classify, load_image  # noqa: E402
from fuzzy_mtled.preprocessing.mask import compute_mask  # noqa: E402

DATA = os.path.join(os.path.dirname(__file__), "..", "app", "data")
NAMES = ["grey-matter", "white-matter", "ventricles", "tumour"]
INIT = [0.43, 0.65, 0.11, 1.0]


def one(path, spacing, centre):
    t = time.perf_counter()
    im = load_image(path)
    mask = compute_mask(im.data)
    cl = classify(im, [], mask, NAMES, INIT)
    m = build_model(im, mask, cl, [3000, 3000, 10, 6000], [0.49, 0.49, 0.1, 0.49], 1000.0, spacing, spacing,
                    loading={"type": "craniotomy", "centre": centre, "radius": 25.0, "depth": 5.75})
    dt = time.perf_counter() - t
    s = m.summary()
    print(f"{os.path.basename(path)} at {spacing} mm: {dt:.2f} s, {s['nodes']} nodes, {s['integration_points']} points, "
          f"{s['support_pairs']} support pairs, {s['loaded_nodes']} loaded nodes")


if __name__ == "__main__":
    one(os.path.join(DATA, "mni_axial_tumour.nii.gz"), 3.0, [-60.0, 30.0])
    one(os.path.join(DATA, "mni_2mm_tumour.nii.gz"), 4.0, [-60.0, 30.0, 18.0])
