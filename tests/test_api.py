"""The public API: top-level names, and a numpydoc docstring on every public name.

The docstring walk follows python-control's docstring test: every name in the
``__all__`` of every public module (and every public method of a public class)
must have a docstring whose ``Parameters`` section (numpydoc's docscrape)
names every parameter of its signature.  For a dataclass or named tuple, whose
constructor parameters are its fields, an ``Attributes`` entry counts too.
"""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil
import subprocess
import sys

import pytest
from numpydoc.docscrape import ClassDoc, FunctionDoc

import fuzzybct

# Public names whose parameters are not documented yet.  The test below also fails
# when one of them becomes documented, so that the list only shrinks.
KNOWN_GAPS = {
    # numba-compiled equation helpers of the kernel: each docstring cites its equation
    # (eqs. (17), (23), (34), R10) but does not list the parameters one by one
    "fuzzybct.controller.compensator_first", "fuzzybct.controller.compensator_middle",
    "fuzzybct.controller.compensator_last", "fuzzybct.controller.command_filter",
    "fuzzybct.controller.adaptive_laws", "fuzzybct.simulation.initial_state",
    # a study record whose free-form "extra" field is not described yet
    "fuzzybct.studies.topologies.TopologyResult",
}


def _public_modules():
    yield fuzzybct
    for info in pkgutil.walk_packages(fuzzybct.__path__, "fuzzybct."):
        if any(part.startswith("_") for part in info.name.split(".")[1:]):
            continue
        yield importlib.import_module(info.name)


def _is_record(obj) -> bool:
    return dataclasses.is_dataclass(obj) or (isinstance(obj, type) and issubclass(obj, tuple)
                                             and hasattr(obj, "_fields"))


def _problems(obj, name: str) -> list[str]:
    if not (inspect.isclass(obj) or inspect.isfunction(obj) or inspect.ismethod(obj)
            or callable(obj) and hasattr(obj, "py_func")):   # numba dispatchers too
        return []
    doc = inspect.getdoc(obj)
    if not doc:
        return [f"{name}: no docstring"]
    try:
        sig = inspect.signature(obj)
    except (TypeError, ValueError):
        return []
    parsed = ClassDoc(obj) if inspect.isclass(obj) else FunctionDoc(getattr(obj, "py_func",
                                                                            obj))
    sections = ["Parameters", "Other Parameters"]
    if _is_record(obj):
        sections.append("Attributes")
    documented = {n.strip().lstrip("*") for sec in sections for p in parsed[sec]
                  for n in p.name.split(",")}
    return [f"{name}: parameter {p!r} is not documented" for p in sig.parameters
            if p not in ("self", "cls") and p not in documented]


def _walk():
    seen, out = set(), {}
    for mod in _public_modules():
        for attr in getattr(mod, "__all__", []):
            if attr.startswith("__"):
                continue
            obj = getattr(mod, attr)
            if id(obj) in seen:
                continue
            seen.add(id(obj))
            name = f"{mod.__name__}.{attr}"
            out[name] = _problems(obj, name)
            if inspect.isclass(obj) and obj.__module__.startswith("fuzzybct"):
                for meth, val in vars(obj).items():
                    if meth.startswith("_"):
                        continue
                    if isinstance(val, (staticmethod, classmethod)):
                        val = val.__func__
                    if inspect.isfunction(val):
                        out[f"{name}.{meth}"] = _problems(val, f"{name}.{meth}")
    return out


def test_top_level_api_names_are_the_objects():
    from fuzzybct import config, performance, simulation, stats

    assert inspect.isfunction(fuzzybct.simulate) and fuzzybct.simulate is simulation.simulate
    assert fuzzybct.load_scenario is config.load_scenario
    assert fuzzybct.parse_scenario is config.parse_scenario
    assert fuzzybct.builtin_scenarios is config.builtin_scenarios
    assert fuzzybct.Scenario is config.Scenario
    assert fuzzybct.ImprovedFTPF is performance.ImprovedFTPF
    assert fuzzybct.summarize is stats.summarize
    assert fuzzybct.METHODS == ("euler-maruyama", "backward-euler", "trapezoidal", "sk-rock")
    for name in fuzzybct.__all__:
        assert getattr(fuzzybct, name) is not None, name
    with pytest.raises(AttributeError):
        fuzzybct.no_such_name  # noqa: B018


def test_no_module_shares_its_name_with_a_function():
    for mod in _public_modules():
        for info in pkgutil.iter_modules(getattr(mod, "__path__", [])):
            assert not callable(getattr(mod, info.name, None)) or inspect.ismodule(
                getattr(mod, info.name)), f"{mod.__name__}.{info.name}"


def test_import_fuzzybct_is_light():
    code = "import sys, fuzzybct; print('numba' in sys.modules, 'matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == ["False", "False"]


def test_every_public_name_has_a_numpydoc_docstring_with_every_parameter():
    found = _walk()
    assert "fuzzybct.simulate" in found and "fuzzybct.plotting.plot_all" in found
    problems = [p for name, probs in found.items() if name not in KNOWN_GAPS for p in probs]
    assert not problems, "\n".join(problems)
    fixed = sorted(n for n in KNOWN_GAPS if n in found and not found[n])
    assert not fixed, f"documented now, remove from KNOWN_GAPS: {fixed}"


def test_every_public_module_declares_its_public_names():
    # the command line module's names are its commands (documented by --help)
    missing = [m.__name__ for m in _public_modules()
               if not hasattr(m, "__all__") and m.__name__ != "fuzzybct.cli"]
    assert not missing
