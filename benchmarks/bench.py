"""``python benchmarks/bench.py [--quick] [options]``: the same as ``fuzzybct bench``.

The benchmark itself is part of the package (``fuzzybct._bench``); this script is kept
for the commands written in the documents.
"""

import sys

from fuzzybct.cli import main

if __name__ == "__main__":
    raise SystemExit(main(["bench", *sys.argv[1:]]))
