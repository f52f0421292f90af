"""Studies built on :func:`fuzzybct.simulation.simulate`.

Each study lives in its own submodule (``fuzzybct.studies.convergence``,
``fuzzybct.studies.noise``, ``fuzzybct.studies.topologies``); the convergence
study is re-exported here:

=====================================  ==============================================
:func:`convergence_study`              time-step convergence of the integrators
                                       against a fine explicit Euler-Maruyama
                                       reference on the same Brownian paths
:func:`convergence_markdown`           the study's table in markdown
:func:`convergence_figure`             statistics vs dt (log-log), reference band
:func:`write_convergence`              ``convergence.nc``, ``.md``, ``.png``, ``.pdf``
=====================================  ==============================================
"""

from fuzzybct.studies.convergence import (ConvergenceResult, convergence_figure,
                                          convergence_markdown, convergence_study,
                                          write_convergence)

__all__ = ["ConvergenceResult", "convergence_study", "convergence_markdown",
           "convergence_figure", "write_convergence"]
