"""A study's settings against those a folder was made with: what a resume compares and names."""

from __future__ import annotations

import json
import math


def jsonable(o):
    """A JSON encoder's fallback: array scalars as numbers, anything else as its text."""
    return o.item() if hasattr(o, "item") else str(o)


_MISSING = object()


def _pairs(a: dict, b: dict, prefix: str = ""):
    """(dotted name, old, new) of every leaf that differs; a subtree on one side only is one entry."""
    for k in dict.fromkeys(list(b) + list(a)):
        va, vb = a.get(k, _MISSING), b.get(k, _MISSING)
        if isinstance(va, dict) and isinstance(vb, dict) and va and vb:
            yield from _pairs(va, vb, f"{prefix}{k}.")
        elif not _same(va, vb):
            yield f"{prefix}{k}", va, vb


def _same(a, b) -> bool:
    nan = lambda x: isinstance(x, float) and math.isnan(x)
    return a == b or (nan(a) and nan(b))


def _show(v, limit: int = 60) -> str:
    """A setting's value in a message: numbers to 6 digits, long values cut."""
    def fmt(x):
        if isinstance(x, dict):
            return "{" + ", ".join(f"{json.dumps(k)}: {fmt(y)}" for k, y in x.items()) + "}"
        if isinstance(x, float):
            return f"{x:.6g}"
        if isinstance(x, list):
            return "[" + ", ".join(fmt(y) for y in x) + "]"
        return json.dumps(x)

    text = fmt(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def differences(old: dict, new: dict, implied: dict | None = None) -> list[str]:
    """Each setting that differs, as "name=old, not new" (nested settings by dotted names).

    Arguments:
        old: the settings a folder was made with (as read back from JSON).
        new: this run's settings.
        implied: setting -> prefix of the settings that follow from it: where the setting
            differs, theirs go unsaid (a tuning's controller implies its start gains).

    Returns:
        One string per differing setting, in the order of `new`'s settings.
    """
    found = list(_pairs(old, json.loads(json.dumps(new, default=jsonable))))
    names = {k for k, _, _ in found}
    hidden = tuple(prefix for key, prefix in (implied or {}).items() if key in names)
    show = lambda v: "(none)" if v is _MISSING else _show(v)
    return [f"{k}={show(va)}, not {show(vb)}" for k, va, vb in found if not (hidden and k.startswith(hidden))]
