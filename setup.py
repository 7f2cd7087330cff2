"""Package discovery only; all metadata lives in pyproject.toml.

`kernels/` and `bindings/` sit at the top of the repository (the layers are visible in the tree) but are
installed as `miretr_fast.kernels` and `miretr_fast.bindings` via `package-dir` in pyproject.toml.
"""
from setuptools import find_packages, setup


def _subpackages(folder: str, prefix: str) -> list[str]:
    return [prefix] + [f"{prefix}.{name}" for name in find_packages(where=folder)]


setup(
    packages=find_packages(include=["miretr_fast", "miretr_fast.*"])
    + _subpackages("kernels", "miretr_fast.kernels")
    + _subpackages("bindings", "miretr_fast.bindings"),
)
