"""The `jaxhydro` command line."""

from __future__ import annotations

import argparse
import os
import sys

from ._version import __version__


def _reproduce(args) -> int:
    from . import reproduce

    report = reproduce.run(args.out)
    return 0 if all(report["checks"].values()) or not args.strict else 1


def _bench(args) -> int:
    import os
    import pathlib

    # the suite lives in the repository's benchmarks/ folder, not in the package
    if not (pathlib.Path.cwd() / "benchmarks" / "__main__.py").exists():
        print("jaxhydro bench: run it from the repository root (where benchmarks/ is)", file=sys.stderr)
        return 2
    sys.path.insert(0, os.getcwd())
    from benchmarks.__main__ import main as bench_main

    return bench_main(args.rest)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="jaxhydro",
        description="Simulate hydraulic robot manipulators under PISMC and IJC control (JAX).",
    )
    p.add_argument("--version", action="version", version=f"jaxhydro {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    r = sub.add_parser("reproduce", help="run the paper's experiment on the default arm; write figures and metrics")
    r.add_argument("--out", default="reproduce_out", help="output folder (default: %(default)s)")
    r.add_argument("--strict", action="store_true", help="exit 1 if any of the study's bars fails")
    r.set_defaults(func=_reproduce)
    b = sub.add_parser("bench", help="run the benchmark suite (same as python -m benchmarks)")
    b.add_argument("rest", nargs=argparse.REMAINDER, help="arguments for the suite (see --help there)")
    b.set_defaults(func=_bench)
    return p


def host_devices() -> None:
    """One XLA host device per CPU core (so batches shard over all cores), unless the
    user set XLA_FLAGS. Must run before JAX starts its CPU backend."""
    if "XLA_FLAGS" not in os.environ:
        os.environ["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={os.cpu_count() or 1}"


def main(argv=None) -> int:
    host_devices()
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
