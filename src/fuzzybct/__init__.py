"""fuzzybct: fuzzy adaptive fault-tolerant bipartite consensus tracking.

The public API lives at the top level, as in numpy or xarray::

    import fuzzybct

    sc = fuzzybct.load_scenario("numerical")
    # 1 % of the printed noise (at 1 the funnel breaks at 0.3-0.5 s), past T_s = 0.8 s
    ds = fuzzybct.simulate(sc, paths=2, horizon=1.0, dt=1e-5, noise_scale=0.01,
                           record_every=1e-3)
    fuzzybct.summarize(ds)

=================================  ===========================================
scenarios                          :func:`load_scenario`, :func:`parse_scenario`,
                                   :func:`builtin_scenarios`, :class:`Scenario`
simulation                         :func:`simulate`, :data:`METHODS`
building blocks                    :class:`SignedDigraph`, :class:`ImprovedFTPF`,
                                   :class:`ClassicFTPF`, :class:`PolynomialFTPF`,
                                   :class:`ExponentialPPF`, :class:`GaussianBasis`,
                                   :class:`Fault`, :class:`FaultSchedule`,
                                   :class:`AgentModel`
results                            :func:`summarize`, :func:`mean_ci`,
                                   :func:`wilson_interval`, :func:`load_result`,
                                   :func:`save_dataset`, :func:`save_mat`
studies                            :func:`convergence_study`, :func:`noise_study`,
                                   :func:`topology_study`, :func:`run_sweep`,
                                   :func:`load_sweep`
diagnosis and tuning               :func:`diagnose` (stiffness, feasibility),
                                   :func:`tune` (settings that keep the funnel)
errors                             :class:`ScenarioError` (a ``ValueError``)
=================================  ===========================================

The names are imported on first use, so ``import fuzzybct`` stays light (no
numba compilation, no matplotlib).
"""

from __future__ import annotations

import importlib

from fuzzybct.errors import ScenarioError

__version__ = "0.1.0"

# public name -> module that defines it
_LAZY = {
    "simulate": "fuzzybct.simulation",
    "load_scenario": "fuzzybct.config",
    "parse_scenario": "fuzzybct.config",
    "builtin_scenarios": "fuzzybct.config",
    "Scenario": "fuzzybct.config",
    "SignedDigraph": "fuzzybct.graph",
    "ImprovedFTPF": "fuzzybct.performance",
    "ClassicFTPF": "fuzzybct.performance",
    "PolynomialFTPF": "fuzzybct.performance",
    "ExponentialPPF": "fuzzybct.performance",
    "GaussianBasis": "fuzzybct.fuzzy",
    "Fault": "fuzzybct.faults",
    "FaultSchedule": "fuzzybct.faults",
    "AgentModel": "fuzzybct.agents",
    "METHODS": "fuzzybct.integrators",
    "summarize": "fuzzybct.stats",
    "mean_ci": "fuzzybct.stats",
    "wilson_interval": "fuzzybct.stats",
    "load_result": "fuzzybct.io",
    "save_dataset": "fuzzybct.io",
    "save_mat": "fuzzybct.io",
    "convergence_study": "fuzzybct.studies.convergence",
    "noise_study": "fuzzybct.studies.noise",
    "topology_study": "fuzzybct.studies.topologies",
    "run_sweep": "fuzzybct.sweep",
    "load_sweep": "fuzzybct.sweep",
    "diagnose": "fuzzybct.diagnosis",
    "tune": "fuzzybct.tuning",
}

__all__ = ["ScenarioError", "__version__", *_LAZY]


def __getattr__(name: str):
    """Import a public name on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'fuzzybct' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
