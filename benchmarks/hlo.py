"""A census of the thunks (kernels) an optimised XLA CPU program runs per control period.

On XLA's CPU runtime every instruction of a computation that is not bookkeeping
(parameters, constants, tuples, bitcasts) runs as one thunk: a fusion, a copy, a
dot, a dynamic-update-slice... At the small batches of gradient tuning the cost of
a control period follows its thunk count, so this counts them in the text of a
compiled program (`compiled.as_text()`), loops weighted by their trip counts.
"""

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


def thunks(comps: dict, name: str) -> collections.Counter:
    """Thunks by opcode that one run of computation `name` executes; a while loop
    counts its body times its known trip count (1 when XLA does not know it), a call
    the computation it calls (under `SMALL_LOOP_FLAGS` XLA wraps each small while loop
    in one; a profile, `jax.profiler` with ``--xla_cpu_enable_xprof_traceme=true``,
    shows the loop's fusions run each as its own thunk, trip by trip)."""
    counts = collections.Counter()
    for line in comps[name]:
        m = _INSTRUCTION.match(line)
        if not m or m.group(2) in NOT_THUNKS:
            continue
        if m.group(2) == "while":
            loop = _WHILE.search(line)
            body, trips = (loop.group(1), int(loop.group(2))) if loop else (re.search(r"body=%([\w.-]+)", line).group(1), 1)
            for op, k in thunks(comps, body).items():
                counts[op] += trips * k
        elif m.group(2) == "call":  # a small loop (`_xla.SMALL_LOOP_FLAGS`): its kernels run one by one
            for op, k in thunks(comps, re.search(r"to_apply=%([\w.-]+)", line).group(1)).items():
                counts[op] += k
        else:
            counts[m.group(2)] += 1
    return counts


def per_period(hlo_text: str, n_steps: int) -> dict:
    """Thunks per control period: the bodies of the loops that run once per period (trip
    count n_steps: the forward time loop, and in a gradient also the backward one), each
    with its nested loops, by opcode; `loops` gives each such loop's total."""
    comps = computations(hlo_text)
    total, loops = collections.Counter(), {}
    for lines in comps.values():
        for line in lines:
            m, loop = _INSTRUCTION.match(line), _WHILE.search(line)
            if m and m.group(2) == "while" and loop and int(loop.group(2)) == n_steps:
                body = thunks(comps, loop.group(1))
                loops[m.group(1)] = sum(body.values())
                total.update(body)
    return dict(total=sum(total.values()), by_op=dict(total.most_common()), loops=loops)


def arithmetic(hlo_text: str) -> collections.Counter:
    """Multiplies, adds and subtracts written in an HLO module's text, fused computations
    included, loops counted once. Against the lowered (unoptimised) module's count it
    shows how much XLA's fusion duplicated: on a CPU it fuses a cheap producer into each
    of its consumers, recomputing the producer's chain in every one of them."""
    ops = re.findall(r" = \S+ (multiply|add|subtract)\(", hlo_text)
    return collections.Counter(ops)
