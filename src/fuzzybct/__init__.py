"""fuzzybct: fuzzy adaptive fault-tolerant bipartite consensus tracking."""

from fuzzybct.errors import ScenarioError

__version__ = "0.1.0"

__all__ = ["ScenarioError", "__version__"]
