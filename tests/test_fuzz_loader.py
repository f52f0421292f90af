"""Fuzz the scenario loader: bad input gives a ScenarioError, never anything else.

(a) Random mutations of the built-in scenarios' dicts go to ``parse_scenario``:
    delete a key, replace a value (by a number of any size or sign, NaN, inf, a
    string, a bool, a list, a table, a date), add a key, truncate a list.
(b) Random text, and mutated TOML text of a built-in, goes to ``load_scenario``
    through a file.

Property: the loader returns a :class:`Scenario` or raises
:class:`ScenarioError` (a one-line :class:`ValueError`), quickly.
"""

from __future__ import annotations

import copy
import os
import tomllib
from importlib import resources

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fuzzybct.config import Scenario, builtin_scenarios, load_scenario, parse_scenario
from fuzzybct.errors import ScenarioError

NAMES = builtin_scenarios()
TEXT = {n: (resources.files("fuzzybct.scenarios") / f"{n}.toml").read_text(encoding="utf-8")
        for n in NAMES}
RAW = {n: tomllib.loads(t) for n, t in TEXT.items()}

# A fixed, reproducible sample by default (about 300 examples in all); set
# FUZZBCT_FUZZ_EXAMPLES=5000 for a deeper, randomised search.
_DEEP = int(os.environ.get("FUZZBCT_FUZZ_EXAMPLES", "0"))
FUZZ = settings(deadline=2000, max_examples=_DEEP or 60, derandomize=not _DEEP,
                database=None,
                suppress_health_check=[HealthCheck.too_slow,
                                       HealthCheck.function_scoped_fixture])


def _paths(obj, prefix=()):
    """Every (container path, key) in a nested dict/list."""
    out = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            out.append(prefix + (k,))
            out.extend(_paths(v, prefix + (k,)))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out.append(prefix + (i,))
            out.extend(_paths(v, prefix + (i,)))
    return out


def _get(obj, path):
    for p in path:
        obj = obj[p]
    return obj


KEYS = sorted({str(p[-1]) for raw in RAW.values() for p in _paths(raw)
               if isinstance(p[-1], str)})

numbers = st.one_of(
    st.integers(min_value=-10, max_value=10),
    st.integers(),                                   # any size, beyond 64 bits too
    st.floats(allow_nan=True, allow_infinity=True),  # NaN, +-inf, subnormal, huge
    st.sampled_from([0, 0.0, -0.0, 1, -1, 1e-300, 1e300, 2 ** 63, -2 ** 63 - 1, 0.5, 1.5]),
)
scalars = st.one_of(
    numbers,
    st.booleans(),
    st.text(max_size=12),
    st.sampled_from(["numerical", "vehicle", "chain", "sine", "constant", "function",
                     "TLOE", "PLOE", "improved", "classic", "polynomial", "exponential",
                     "euler-maruyama", "math:sin", "no_such_mod:f", "a:b:c", ":", ""]),
    st.dates(), st.datetimes(), st.times(),
    st.none(),
)
values = st.recursive(
    scalars,
    lambda inner: st.one_of(st.lists(inner, max_size=5),
                            st.dictionaries(st.sampled_from(KEYS) | st.text(max_size=6),
                                            inner, max_size=3)),
    max_leaves=12,
)


USER_SPECS = ["math:sin", "math:pi", "numpy:sin", "fuzzybct.config:load_scenario",
              "fuzzybct.agents:numerical_dynamics", "fuzzybct.agents:chain_dynamics",
              "os.path:join", "no_such_mod_xyz:f", "fuzzybct:nothing", "fuzzybct:", ":f",
              "builtins:len"]


def _check(result_or_exc):
    if isinstance(result_or_exc, Scenario):
        return
    err = result_or_exc
    assert isinstance(err, ScenarioError), f"{type(err).__name__}: {err}"
    assert isinstance(err, ValueError)
    msg = str(err)
    assert msg and "\n" not in msg


def _parse(data, source="<fuzz>"):
    try:
        return parse_scenario(data, source=source)
    except ScenarioError as err:
        return err


def _load(path):
    try:
        return load_scenario(path)
    except ScenarioError as err:
        return err


# --------------------------------------------------------------------------
# (a) mutated dicts
# --------------------------------------------------------------------------

@st.composite
def mutated(draw):
    name = draw(st.sampled_from(NAMES))
    data = copy.deepcopy(RAW[name])
    for _ in range(draw(st.integers(1, 3))):
        paths = _paths(data)
        op = draw(st.sampled_from(["leaf", "tweak", "delete", "replace", "number", "leaf",
                                   "add", "truncate", "tweak", "user"]))
        if op == "user":  # "module:function" specs that import but are no leader / model
            spec = draw(st.sampled_from(USER_SPECS))
            if draw(st.booleans()):
                data["leader_signal"] = {"kind": "function", "function": spec}
            elif isinstance(data.get("agents"), dict):
                data["agents"]["model"] = spec
                data["agents"]["order"] = draw(st.sampled_from([2, 3, 1, None]))
            continue
        if op in ("leaf", "tweak"):  # numeric leaves: reach the checks behind the types
            paths = [q for q in paths if isinstance(_get(data, q), (int, float))
                     and not isinstance(_get(data, q), bool)]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent, key = _get(data, path[:-1]), path[-1]
        if op == "delete":
            del parent[key]
        elif op == "replace":
            parent[key] = draw(values)
        elif op in ("number", "leaf"):
            parent[key] = draw(numbers)
        elif op == "add":
            table = parent if isinstance(parent, dict) else data
            table[draw(st.sampled_from(KEYS) | st.text(min_size=1, max_size=8))] = draw(values)
        elif op == "truncate":
            target = parent[key]
            if isinstance(target, list):
                parent[key] = target[:draw(st.integers(0, max(0, len(target) - 1)))]
            else:
                parent[key] = [target] * draw(st.integers(0, 3))
        else:  # tweak a number: sign, scale, small offsets (the values that pass types)
            v = parent[key]
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                f = draw(st.sampled_from([-1, 0, 0.5, 2, 10, 1e6, 1e-6]))
                parent[key] = type(v)(v * f) if isinstance(v, float) else int(v * f)
    return data


@FUZZ
@given(mutated())
def test_mutated_builtin_dicts(data):
    _check(_parse(data))


@FUZZ
@given(values)
def test_arbitrary_top_level_values(data):
    _check(_parse(data))


# --------------------------------------------------------------------------
# (b) random and mutated text through a file
# --------------------------------------------------------------------------

@st.composite
def mutated_text(draw):
    text = TEXT[draw(st.sampled_from(NAMES))]
    for _ in range(draw(st.integers(1, 3))):
        lines = text.split("\n")
        i = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["delete_line", "replace_value", "insert", "chars",
                                   "truncate", "duplicate_line"]))
        if op == "delete_line":
            del lines[i]
        elif op == "replace_value" and "=" in lines[i]:
            key = lines[i].split("=", 1)[0]
            lines[i] = key + "= " + draw(st.sampled_from(
                ["nan", "inf", "-inf", "0", "-1", "1e400", "99999999999999999999", '"x"',
                 "true", "[]", "[[]]", "{}", "1979-05-27", "[1, 2", "0.0", "-0.0", "1e-320",
                 "[nan]", '"numerical"', "[1, -1]", "2.5"]))
        elif op == "insert":
            lines.insert(i, draw(st.text(max_size=30)))
        elif op == "chars":
            line = lines[i]
            j = draw(st.integers(0, len(line)))
            lines[i] = line[:j] + draw(st.text(max_size=4)) + line[j + 1:]
        elif op == "truncate":
            lines = lines[:i]
        else:
            lines.insert(i, lines[i])
        text = "\n".join(lines)
    return text


@pytest.fixture(scope="module")
def fuzz_file(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz") / "scenario.toml"


@FUZZ
@given(mutated_text())
def test_mutated_toml_text(fuzz_file, text):
    fuzz_file.write_text(text, encoding="utf-8", errors="surrogatepass")
    _check(_load(fuzz_file))


@FUZZ
@given(st.one_of(st.text(max_size=200),
                 st.binary(max_size=100).map(lambda b: b.decode("latin-1"))))
def test_random_text(fuzz_file, text):
    fuzz_file.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    _check(_load(fuzz_file))


@FUZZ
@given(st.binary(max_size=200))
def test_random_bytes(fuzz_file, data):
    fuzz_file.write_bytes(data)
    _check(_load(fuzz_file))


# --------------------------------------------------------------------------
# cases the fuzzer found (kept as plain regressions)
# --------------------------------------------------------------------------

@pytest.mark.parametrize("mutate", [
    lambda d: d["controller"].__setitem__("k", 10 ** 400),
    lambda d: d["simulation"].__setitem__("horizon", 1e6),
    lambda d: d["agents"].__setitem__("noise_dim", 0),
    lambda d: d["simulation"].__setitem__("method", "rk4"),
    lambda d: (d["performance"].__setitem__("sigma_infty", 0.05),
               d["performance"].pop("sigma_inf")),
    lambda d: d["leader_signal"].update(kind="function", function="math:sin"),
    lambda d: d["leader_signal"].update(kind="function", function="fuzzybct.config:load_scenario"),
    lambda d: d["agents"].update(model="math:sin", order=2),
    lambda d: d["controller"].__setitem__("width", 1e-300),
    lambda d: d["graph"]["adjacency"][2].__setitem__(3, "1"),
], ids=["huge-int", "long-horizon", "noise-dim-0", "method", "misspelt-key", "builtin-leader",
        "uncompilable-leader", "builtin-model", "tiny-width", "string-weight"])
def test_regressions(mutate):
    data = copy.deepcopy(RAW["numerical"])
    mutate(data)
    out = _parse(data)
    assert isinstance(out, ScenarioError)
    _check(out)
