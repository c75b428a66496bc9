"""A tuning's checkpoint: its arrays with `eqx.tree_serialise_leaves`, its settings and progress as JSON.

OUT/checkpoint.json holds the settings the run was made with, the progress (steps done,
scores, warnings, history) and the name of the leaves file, OUT/checkpoint_NNNNNN.eqx (the
gains, the optimiser's state and the best gains). A new leaves file is written before the
JSON that names it replaces the old one, so an interrupted write leaves the last complete
checkpoint readable. A resume compares the settings and names each that differs.
"""

from __future__ import annotations

import json
import os
import pathlib

import equinox as eqx
import jax

from ..._version import __version__
from ..settings import differences, jsonable

CHECKPOINT = "checkpoint.json"
_LEAVES = "checkpoint_{:06d}.eqx"
_PICKLED = "checkpoint.pkl"  # the format before this one: not read


def open_run(out, settings: dict, like, resume: bool):
    """A run's folder: its checkpoint where the run resumes (`load`), None for a new run;
    a new run into a folder that holds one is refused (it is never overwritten unasked).

    Arguments:
        out: the run's folder.
        settings: this run's settings.
        like: a pytree of the leaves' structure.
        resume: whether the run continues the folder's checkpoint.

    Returns:
        `load`'s result, or None for a new run.
    """
    if resume:
        return load(out, settings, like)
    if (pathlib.Path(out) / CHECKPOINT).exists():
        raise ValueError(f"{str(out)!r} already holds a tuning run ({CHECKPOINT}); pass resume=True (--resume) "
                         "to continue it, or choose another output folder")  # fmt: skip
    return None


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
    diff = differences(doc["settings"], settings, implied={"controller": "start_gains."})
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
    tmp.write_text(json.dumps(doc, indent=0, default=jsonable))
    os.replace(tmp, out / CHECKPOINT)  # from here on the new leaves are the checkpoint
    for old in out.glob("checkpoint_*.eqx"):
        if old.name != name:
            old.unlink()
    tmp = out / "history.tmp"
    tmp.write_text(json.dumps(progress["history"], indent=0, default=jsonable))
    os.replace(tmp, out / "history.json")
