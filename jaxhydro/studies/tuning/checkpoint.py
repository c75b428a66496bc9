"""A tuning's checkpoint: its arrays with `eqx.tree_serialise_leaves`, its settings and progress as JSON.

OUT/checkpoint.json holds the settings the run was made with, the progress (steps done,
scores, warnings, history) and the name of the leaves file, OUT/checkpoint_NNNNNN.eqx (the
gains, the optimiser's state and the best gains). A new leaves file is written before the
JSON that names it replaces the old one, so an interrupted write leaves the last complete
checkpoint readable. A resume compares the settings and names each that differs.
"""

from __future__ import annotations

import json
import math
import os
import pathlib

import equinox as eqx
import jax

from ..._version import __version__

CHECKPOINT = "checkpoint.json"
_LEAVES = "checkpoint_{:06d}.eqx"
_PICKLED = "checkpoint.pkl"  # the format before this one: not read


def _jsonable(o):
    return o.item() if hasattr(o, "item") else str(o)


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _same(a, b) -> bool:
    nan = lambda x: isinstance(x, float) and math.isnan(x)
    return a == b or (nan(a) and nan(b))


def _show(v, limit: int = 60) -> str:
    """A setting's value in a message: numbers to 6 digits, long values cut."""
    def fmt(x):
        if isinstance(x, float):
            return f"{x:.6g}"
        if isinstance(x, list):
            return "[" + ", ".join(fmt(y) for y in x) + "]"
        return json.dumps(x)

    text = fmt(v)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def differences(old: dict, new: dict) -> list[str]:
    """Each setting that differs, as "name=old, not new" (nested settings by dotted names).

    Where the controller differs, its start gains' differences go unsaid (they follow).

    Arguments:
        old: the settings a folder was made with (as read back from JSON).
        new: this run's settings.

    Returns:
        One string per differing setting, in the order of `new`'s settings.
    """
    a, b = _flatten(old), _flatten(json.loads(json.dumps(new, default=_jsonable)))
    missing = object()
    show = lambda v: "(none)" if v is missing else _show(v)
    keys = [k for k in dict.fromkeys(list(b) + list(a)) if not _same(a.get(k, missing), b.get(k, missing))]
    if "controller" in keys:
        keys = [k for k in keys if not k.startswith("start_gains.")]
    return [f"{k}={show(a.get(k, missing))}, not {show(b.get(k, missing))}" for k in keys]


def load(out, settings: dict, like):
    """The checkpoint in `out`, checked against this run's `settings`.

    Arguments:
        out: the run's folder.
        settings: this run's settings (what `tune` records).
        like: a pytree of the leaves' structure (start gains, optimiser state, best gains).

    Returns:
        None where `out` holds no checkpoint, else (tree, progress): the leaves read into
        `like`'s structure and the JSON's progress (steps_done, history, ...).

    Raises:
        ValueError: the folder was made with other settings (each named, with both values),
            or holds a checkpoint of the earlier pickled format.
    """
    out = pathlib.Path(out)
    path = out / CHECKPOINT
    if not path.exists():
        if (out / _PICKLED).exists():
            raise ValueError(f"--resume: {str(out)!r} holds a checkpoint.pkl of an earlier jaxhydro, which this "
                             "one does not read (start a new --out or drop --resume)")  # fmt: skip
        return None
    doc = json.loads(path.read_text())
    diff = differences(doc["settings"], settings)
    if diff:
        raise ValueError(f"--resume: {str(out)!r} was made with {'; '.join(diff)} (start a new --out or drop "
                         "--resume)")  # fmt: skip
    tree = eqx.tree_deserialise_leaves(out / doc["leaves"], like)
    return tree, doc["progress"]


def save(out, settings: dict, tree, progress: dict) -> None:
    """Write the checkpoint (and OUT/history.json, the history so far).

    Arguments:
        out: the run's folder (created where missing).
        settings: the run's settings.
        tree: the pytree of arrays (gains, optimiser state, best gains).
        progress: JSON-able progress; its "steps_done" names the leaves file.
    """
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    name = _LEAVES.format(progress["steps_done"])
    tmp = out / (name + ".tmp")
    eqx.tree_serialise_leaves(tmp, jax.device_get(tree))
    os.replace(tmp, out / name)
    doc = dict(version=__version__, settings=settings, leaves=name, progress=progress)
    tmp = out / (CHECKPOINT + ".tmp")
    tmp.write_text(json.dumps(doc, indent=0, default=_jsonable))
    os.replace(tmp, out / CHECKPOINT)  # from here on the new leaves are the checkpoint
    for old in out.glob("checkpoint_*.eqx"):
        if old.name != name:
            old.unlink()
    tmp = out / "history.tmp"
    tmp.write_text(json.dumps(progress["history"], indent=0, default=_jsonable))
    os.replace(tmp, out / "history.json")
