"""Taichi kernels: neo-Hookean TLED forces and adaptive dynamic relaxation. Pure compute: no I/O, and
no ``ti.init`` at import (the app initialises Taichi).

* ``relax.solve(model, settings) -> Solution``: the one entry point of a solve (system, solver, relaxation, checks);
* ``system.py``: a preprocessing Model as flat NumPy arrays (``System``) with the precomputed MLS derivatives;
* ``solver.py`` (``TLEDSolver``) and its rooms ``layout.py`` (fields), ``forces.py`` (stress, forces, update),
  ``constraints.py`` (essential BCs, contact); ``physics.py``: the Taichi functions they share;
* ``relax.py`` (the step loop, its damping and termination) over ``relaxation.py`` (the pure formulas);
* ``reference.py`` and ``neohookean.py``: the NumPy twins the tests compare the kernels with.
"""
