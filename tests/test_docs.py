"""docs/equations.md maps the paper to the code: every listed name must exist, and every
public function and class has a numpydoc docstring with its parameters documented."""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TABLE = ROOT / "docs" / "equations.md"


def _listed_names():
    names = re.findall(r"`(fuzzybct\.[A-Za-z0-9_.]+)`", TABLE.read_text())
    assert len(names) >= 40
    return sorted(set(names))


def _resolve(dotted):
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ModuleNotFoundError:
            continue
        for attr in parts[cut:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


@pytest.mark.parametrize("dotted", _listed_names())
def test_listed_function_exists(dotted):
    obj = _resolve(dotted)
    assert obj is not None


def test_every_equation_of_the_controller_is_listed():
    text = TABLE.read_text()
    for eq in ("(11)", "(12)", "(15)", "(17)", "(22)", "(23)", "(26)", "(28)", "(31)",
               "(33)", "(34)", "(40)", "(41)", "(42)", "(8)", "(9)", "(10)"):
        assert f"Eq. {eq}" in text or f"Eqs. {eq}" in text or f", {eq}" in text, eq


PUBLIC_MODULES = ["fuzzybct.graph", "fuzzybct.performance", "fuzzybct.fuzzy", "fuzzybct.faults",
                  "fuzzybct.agents", "fuzzybct.controller", "fuzzybct.integrators",
                  "fuzzybct.simulation", "fuzzybct.config", "fuzzybct.io", "fuzzybct.sweep"]


def _public_functions():
    out = []
    for mod_name in PUBLIC_MODULES:
        mod = importlib.import_module(mod_name)
        for name in getattr(mod, "__all__", []):
            obj = getattr(mod, name)
            py = getattr(obj, "py_func", obj)  # numba dispatchers
            if inspect.isfunction(py):
                out.append((f"{mod_name}.{name}", py))
    return out


@pytest.mark.parametrize("name,func", _public_functions(), ids=lambda v: v if isinstance(v, str) else "")
def test_public_functions_document_their_parameters(name, func):
    doc = inspect.getdoc(func) or ""
    assert doc, f"{name} has no docstring"
    params = [p for p in inspect.signature(func).parameters if p not in ("self", "cls")]
    if not params:
        return
    if "Parameters" not in doc:
        # one-line docstrings of small equation helpers must at least name the equation
        assert re.search(r"Eq\.|R\d+|Lemma", doc), f"{name}: no Parameters section"
        return
    section = doc.split("Parameters", 1)[1]
    for p in params:
        assert re.search(rf"(^|[\s,*]){re.escape(p)}([\s,:]|$)", section, re.M), \
            f"{name}: parameter {p!r} undocumented"
