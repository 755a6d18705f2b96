"""Taichi kernels: neo-Hookean TLED forces and adaptive dynamic relaxation. Pure compute: no I/O, and
no ``ti.init`` at import (the app initialises Taichi)."""
