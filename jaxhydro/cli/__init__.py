"""The `jaxhydro` command line: one module per verb (`reproduce`, `simulate`, `montecarlo`,
`tune`, `robustness-map`, `bench`), the options they share in `options`.

Importing this package builds no study: each verb imports what it runs when it runs.
"""

from __future__ import annotations

import os
import sys

from .. import _xla
from .._version import __version__
from . import bench, montecarlo, options, reproduce, robustness_map, simulate, tune

VERBS = (reproduce, simulate, montecarlo, tune, robustness_map, bench)


def build_parser() -> options.Parser:
    """The parser of every verb and its options."""
    p = options.Parser(
        prog="jaxhydro",
        description="Simulate hydraulic robot manipulators under PISMC and IJC control (JAX).",
    )
    p.add_argument("--version", action="version", version=f"jaxhydro {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for verb in VERBS:
        verb.add_parser(sub)
    return p


def compilation_cache() -> None:
    """Keep compiled programs on disk ($JAXHYDRO_CACHE/xla, default ~/.cache/jaxhydro/xla), so a
    second run of the same study skips XLA's compilation (seconds to a minute per rollout
    configuration), unless the user configured JAX's cache (JAX_COMPILATION_CACHE_DIR) or
    set JAXHYDRO_XLA_CACHE=0."""
    if "JAX_COMPILATION_CACHE_DIR" in os.environ or os.environ.get("JAXHYDRO_XLA_CACHE", "1") == "0":
        return
    import jax

    from ..kernels.symbolic import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir().parent / "xla"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def main(argv=None) -> int:
    """Run the command line `argv` (default: sys.argv[1:]); returns the exit status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    # reproduce compiles about 40 programs and runs each a few times: compile time dominates
    _xla.configure(fast_compile=argv[:1] == ["reproduce"])  # before JAX starts its backend
    compilation_cache()
    if argv[:1] == ["bench"]:
        return bench.run(argv[1:])
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    problem = options.out_problem(args)  # before any work: a bad folder is found in a second, not at the end
    if problem:
        print(f"jaxhydro {args.command}: {problem}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except KeyboardInterrupt:  # one line, not a traceback: what finished is on disk
        again = f"; rerun with --resume to continue from {args.out}" if hasattr(args, "resume") else ""
        print(f"jaxhydro {args.command}: interrupted{again}", file=sys.stderr)
        return 130
