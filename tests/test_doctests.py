"""Run the examples in the docstrings of the installed package."""

import doctest
import importlib
import pkgutil

import pytest

import fluxpilot

MODULES = sorted(m.name for m in pkgutil.iter_modules(fluxpilot.__path__, "fluxpilot."))


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest(s) failed in {name}"
