"""The benchmark suite, run from a checkout: writes benchmarks/results/latest.json
and its tables as Markdown, benchmarks/results/latest.md.

    .venv/bin/python benchmarks/bench.py [--points N] [options]

The same as ``squealjax bench`` (whose default output is ./bench.json); the
code is :mod:`squealjax.benchmark`, options in ``--help`` and in README.md here.
"""

import sys
from pathlib import Path

from squealjax.benchmark import main

if __name__ == "__main__":
    results = Path(__file__).resolve().parent / "results"
    sys.exit(main(default_out=str(results / "latest.json"), default_markdown=str(results / "latest.md")))
