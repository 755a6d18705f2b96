"""fuzzy-mtled: brain shift from a preoperative MRI without segmentation and without meshing.

``fuzzy_mtled.open_case(path)`` opens a case for solving again and again (``fuzzy_mtled.app.api``, docs/api.md);
the stages are the subpackages ``preprocessing``, ``taichi_kernels`` and ``app``."""


def __getattr__(name):
    # the API on first use: importing the package (as every `mtled` command does) loads none of it
    if name in ("open_case", "demo_case"):
        from fuzzy_mtled.app import api

        return getattr(api, name)
    raise AttributeError(f"module 'fuzzy_mtled' has no attribute {name!r}")
