"""The Examples sections of the public API run and print what they say (doctest)."""

import doctest
import importlib
import pkgutil

import pytest

import ipicl

# examples that run a whole fit or sweep: seconds to tens of seconds each
_SLOW = {"ipicl.fit", "ipicl.frame", "ipicl.pipeline", "ipicl.sweeps"}

_MODULES = sorted(m.name for m in pkgutil.walk_packages(ipicl.__path__, "ipicl.") if m.name != "ipicl.__main__")


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if n in _SLOW else n for n in _MODULES])
def test_examples_run(name):
    module = importlib.import_module(name)
    result = doctest.testmod(module, optionflags=doctest.ELLIPSIS | doctest.NORMALIZE_WHITESPACE)
    assert result.failed == 0, (f"{result.failed} of {result.attempted} examples of {name} failed: "
                                f"pytest --doctest-modules {module.__file__} shows them")
