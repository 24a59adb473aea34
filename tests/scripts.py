"""The repository's scripts (benchmarks/, docs/results/) as modules for the tests: their folders are not packages."""

import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parent.parent


def load_script(relative: str):
    """The script at `relative` (from the repository's root, e.g. 'benchmarks/compare.py'), imported."""
    path = ROOT / relative
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
