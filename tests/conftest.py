import os

os.environ.setdefault("TI_SKIP_VERSION_CHECK", "ON")
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")

import pytest


@pytest.fixture(scope="session")
def taichi_f64():
    from app.runtime import init_taichi

    init_taichi("cpu", "f64")
    return True
