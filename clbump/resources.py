"""Where the bundled kernels and meshes are: installed package data, or the source tree.

An installed clbump has them as the packages ``clbump.kernels`` and
``clbump.meshes`` (pyproject.toml maps the top-level ``kernels/`` and
``meshes/`` folders there). Run from a source checkout without installing
(``python -m pytest`` puts the checkout first on ``sys.path``), they are the
folders beside the package.
"""

from __future__ import annotations

import importlib
from importlib import resources
from pathlib import Path


def data_dir(name: str):
    """The folder of bundled data ``name`` ("kernels" or "meshes"), as a Traversable."""
    try:
        return resources.files(importlib.import_module(f"clbump.{name}"))
    except ModuleNotFoundError:
        return Path(__file__).resolve().parent.parent / name
