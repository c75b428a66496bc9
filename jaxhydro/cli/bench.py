"""`jaxhydro bench`: the benchmark suite of a repository clone (its `benchmarks/` folder)."""

from __future__ import annotations

import argparse
import os
import pathlib
import sys


def add_parser(sub) -> None:
    b = sub.add_parser(
        "bench", add_help=False,  # --help goes to the suite, which lists its own options
        help="run the benchmark suite of a repository clone (python -m benchmarks); bench --help lists its options",
    )  # fmt: skip
    b.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the suite")
    b.set_defaults(func=lambda args: run(args.rest))


def run(rest) -> int:
    """Everything after `bench` goes to the suite (its --help too)."""
    # the suite lives in the repository's benchmarks/ folder, not in the package
    if not (pathlib.Path.cwd() / "benchmarks" / "__main__.py").exists():
        print(
            "jaxhydro bench: the benchmark suite is not part of the installed package; it lives in the "
            "benchmarks/ folder of the jaxhydro repository. Clone the repository, install it from there "
            "(pip install -e .) and run `jaxhydro bench --help` from the clone's root.",
            file=sys.stderr,
        )
        return 2
    sys.path.insert(0, os.getcwd())
    from benchmarks.__main__ import main as bench_main

    return bench_main(list(rest))
