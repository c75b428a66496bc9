"""A census of the kernels an optimised XLA CPU program runs per control period.

Every instruction of a computation that is not bookkeeping (parameters, constants,
tuples, bitcasts) is one kernel: a fusion, a copy, a dot, a dynamic-update-slice...,
each a pass over its operands (under vmap, (B,) arrays). Outside small loops each runs
as a thunk of XLA's CPU runtime; under `jaxhydro._xla.SMALL_LOOP_FLAGS` XLA wraps each
small while loop in a `call` compiled as one function (a `jax.profiler` trace with
``--xla_cpu_enable_xprof_traceme=true`` and those flags shows the whole time loop as one
event), whose kernels run inside it without a dispatch each. This counts the kernels in
the text of a compiled program (`compiled.as_text()`), loops weighted by their trip
counts: the work a control period does, pass by pass."""

from __future__ import annotations

import collections
import re

NOT_THUNKS = {"parameter", "constant", "get-tuple-element", "tuple", "bitcast"}
_HEADER = re.compile(r"^(?:ENTRY )?%(\S+) .*\{$")
_INSTRUCTION = re.compile(r"^\s*(?:ROOT )?%(\S+) = .+? ([\w-]+)\(")
_WHILE = re.compile(r'body=%([\w.-]+).*?"known_trip_count":\{"n":"(\d+)"')


def computations(hlo_text: str) -> dict[str, list[str]]:
    """name -> the instruction lines of each computation in the module's text."""
    comps, current = {}, None
    for line in hlo_text.splitlines():
        header = None if line.startswith(" ") else _HEADER.match(line)
        if header:
            current = comps.setdefault(header.group(1), [])
        elif current is not None and line.strip() == "}":
            current = None
        elif current is not None:
            current.append(line)
    return comps


ARITHMETIC = ("multiply", "add", "subtract", "negate", "divide", "sqrt", "select")


def _loop(line):
    """(body, trips) of a while instruction's line (trips 1 when XLA does not know them)."""
    loop = _WHILE.search(line)
    return (loop.group(1), int(loop.group(2))) if loop else (re.search(r"body=%([\w.-]+)", line).group(1), 1)


def _census(comps: dict, name: str, counted, enter: tuple, memo: dict) -> collections.Counter:
    """The instructions (by opcode) for which `counted(opcode)` holds that one run of
    computation `name` executes: a while loop counts its body times its known trip count
    (`_loop`), the opcodes in `enter` (call, fusion) the computation they call."""
    if name not in memo:
        counts = collections.Counter()
        for line in comps[name]:
            m = _INSTRUCTION.match(line)
            if not m:
                continue
            op = m.group(2)
            if op == "while":
                body, trips = _loop(line)
                counts.update({o: trips * k for o, k in _census(comps, body, counted, enter, memo).items()})
            elif op in enter:
                callee = re.search(r"(?:to_apply|calls)=%([\w.-]+)", line).group(1)
                counts.update(_census(comps, callee, counted, enter, memo))
            elif counted(op):
                counts[op] += 1
        memo[name] = counts
    return memo[name]


def thunks(comps: dict, name: str) -> collections.Counter:
    """Kernels by opcode that one run of computation `name` executes; a while loop
    counts its body times its known trip count (1 when XLA does not know it), a call
    the kernels of the computation it calls (under `SMALL_LOOP_FLAGS` XLA wraps each
    small while loop in one)."""
    return _census(comps, name, lambda op: op not in NOT_THUNKS, ("call",), {})


def _arithmetic_in(comps: dict, name: str, memo: dict) -> collections.Counter:
    """The elementwise `ARITHMETIC` that one run of computation `name` executes, inside its
    kernels (fused computations) included, loops weighted by their trips."""
    return _census(comps, name, lambda op: op in ARITHMETIC, ("call", "fusion"), memo)


def per_period(hlo_text: str, n_steps: int) -> dict:
    """Kernels per control period: the bodies of the loops that run once per period (trip
    count n_steps: the forward time loop, and in a gradient also the backward one), each
    with its nested loops, by opcode; `loops` gives each such loop's total, `arithmetic`
    the elementwise operations (`ARITHMETIC`) those kernels execute per period, by opcode
    (each an operation on a (B,) array; XLA's fusion may have copied a shared chain into
    several kernels, and this counts every copy): on a CPU the measure that follows the
    programs' times best."""
    comps = computations(hlo_text)
    total, loops, arithmetic, memo = collections.Counter(), {}, collections.Counter(), {}
    for lines in comps.values():
        for line in lines:
            m, loop = _INSTRUCTION.match(line), _WHILE.search(line)
            if m and m.group(2) == "while" and loop and int(loop.group(2)) == n_steps:
                body = thunks(comps, loop.group(1))
                loops[m.group(1)] = sum(body.values())
                total.update(body)
                arithmetic.update(_arithmetic_in(comps, loop.group(1), memo))
    return dict(total=sum(total.values()), by_op=dict(total.most_common()), loops=loops,
                arithmetic=sum(arithmetic.values()), arithmetic_by_op=dict(arithmetic.most_common()))  # fmt: skip


def arithmetic(hlo_text: str) -> collections.Counter:
    """Multiplies, adds and subtracts written in an HLO module's text, fused computations
    included, loops counted once. Against the lowered (unoptimised) module's count it
    shows how much XLA's fusion duplicated: on a CPU it fuses a cheap producer into each
    of its consumers, recomputing the producer's chain in every one of them."""
    ops = re.findall(r" = \S+ (multiply|add|subtract)\(", hlo_text)
    return collections.Counter(ops)
