"""Preprocessing: from a brain image to a mesh-free model (NumPy/SciPy/scikit-image only)."""
from .errors import InputError
from .image import Image, load_image
from .model import Classification, DiscretisationSettings, Materials, Model, build_model, classify

__all__ = ["InputError", "Image", "load_image", "Classification", "Model", "Materials", "DiscretisationSettings", "build_model", "classify"]
