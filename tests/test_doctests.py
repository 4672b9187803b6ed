"""Run the examples in the docstrings of every module of the installed package."""

import doctest
import importlib
import pkgutil

import pytest

import fluxpilot

MODULES = sorted(m.name for m in pkgutil.walk_packages(fluxpilot.__path__, "fluxpilot.")
                 if not m.name.endswith("__main__"))


def test_every_subpackage_is_walked():
    # a guard for the walk itself: the modules of the subpackages must be found
    assert "fluxpilot.model.plume" in MODULES and "fluxpilot.cli.main" in MODULES


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, f"{result.failed} doctest(s) failed in {name}"
