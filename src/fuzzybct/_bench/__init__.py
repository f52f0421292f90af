"""The benchmark of ``fuzzybct bench`` (private): the timed workloads
(:mod:`fuzzybct._bench.bench`) and the two peers the kernel is measured against, the
NumPy peer (:mod:`fuzzybct._bench.peer_numpy`) and the JAX peer
(:mod:`fuzzybct._bench.peer_jax`, optional extra ``bench``).  Part of the installed
package, so that the benchmark runs wherever the package is installed.
"""
