"""The worked examples in the public docstrings are tests: each one runs and prints what it says.

They are collected from the installed `lagrax.*` modules (not the source folders by path, which
would import a second copy of each module under its folder name).
"""

import doctest
import importlib
import pkgutil

import pytest

import lagrax

PACKAGES = ["lagrax.dynamics", "lagrax.control", "lagrax.optimize"]


def _modules():
    for package_name in PACKAGES:
        package = importlib.import_module(package_name)
        yield package_name
        for info in pkgutil.iter_modules(package.__path__, package_name + "."):
            yield info.name


def _examples():
    """Every example in the docstrings of each module's public names (its `__all__`)."""
    finder = doctest.DocTestFinder(exclude_empty=True)
    for module_name in _modules():
        module = importlib.import_module(module_name)
        for name in getattr(module, "__all__", []):
            obj = getattr(module, name)
            if getattr(obj, "__module__", None) != module_name:
                continue  # re-exported: tested where it is defined
            for test in finder.find(obj, f"{module_name}.{name}", module=module):
                if test.examples:
                    yield pytest.param(test, id=test.name)


@pytest.mark.parametrize("test", list(_examples()))
def test_docstring_example(test):
    runner = doctest.DebugRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    try:
        runner.run(test, out=lambda _: None)
    except doctest.DocTestFailure as failure:
        pytest.fail(
            f"{test.name}: example\n{failure.example.source}expected\n{failure.example.want}"
            f"got\n{failure.got}"
        )
    except doctest.UnexpectedException as error:
        raise error.exc_info[1] from None


def test_every_public_package_imports():
    assert lagrax.__version__
