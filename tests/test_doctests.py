"""The ``>>>`` examples in the docstrings of the public functions run, and
say what those functions return (a wrong example fails here)."""

import doctest
import importlib

import pytest

MODULES = [
    "perfception.options",
    "perfception.shapes",
    "perfception.cli",
    "perfception.radiance.render.rays",
    "perfception.radiance.render.torch_renderer",
    "perfception.learn.sparse.functional.conv",
    "perfception.dataset.manifest",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.attempted > 0, f"{name} has no examples"
    assert result.failed == 0
