"""Input validation shared by every parameter and entry point.

Checks run only on concrete values (plain Python numbers, NumPy or committed
JAX arrays). When a value is a tracer -- inside `jax.jit`, `jax.vmap` or
`jax.grad` -- the check is skipped: tracing must not break, and the values were
already checked when the parameters were first built from concrete numbers.
Every error names the parameter and the allowed range.
"""

from __future__ import annotations

import os
import pathlib

import jax
import numpy as np


def is_concrete(x) -> bool:
    """True when `x` holds values (no tracer anywhere in the pytree)."""
    return not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree_util.tree_leaves(x))


def _values(name: str, x):
    try:
        v = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name} must be numeric, got {x!r}") from exc
    return v


def check_finite(name: str, x) -> None:
    if not is_concrete(x):
        return
    v = _values(name, x)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name} must be finite, got {v}")


def check_range(name: str, x, *, lo=None, hi=None, lo_open=False, hi_open=False, unit=""):
    """Raise ValueError unless every entry of `x` is finite and in the interval.

    `lo`/`hi` of None mean unbounded; `lo_open`/`hi_open` exclude the end.
    """
    if not is_concrete(x):
        return
    v = _values(name, x)
    ok = np.isfinite(v)
    if lo is not None:
        ok &= (v > lo) if lo_open else (v >= lo)
    if hi is not None:
        ok &= (v < hi) if hi_open else (v <= hi)
    if not np.all(ok):
        left = "-inf" if lo is None else f"{lo:g}"
        right = "inf" if hi is None else f"{hi:g}"
        interval = ("(" if lo_open or lo is None else "[") + left + ", " + right
        interval += ")" if hi_open or hi is None else "]"
        u = f" {unit}" if unit else ""
        raise ValueError(f"{name} must be finite and in {interval}{u}, got {v}")


def check_positive(name: str, x, unit: str = "") -> None:
    check_range(name, x, lo=0.0, lo_open=True, unit=unit)


def check_nonnegative(name: str, x, unit: str = "") -> None:
    check_range(name, x, lo=0.0, unit=unit)


def check_delay(delay) -> int:
    """A delay in whole control periods: an int >= 0 (not a bool), else ValueError."""
    if isinstance(delay, bool) or not isinstance(delay, (int, np.integer)) or delay < 0:
        raise ValueError(f"delay must be a whole number of control periods >= 0, got {delay!r}")
    return int(delay)


def check_shape(name: str, x, shape: tuple) -> None:
    """Shapes are static even under tracing, so this check always runs."""
    got = tuple(np.shape(x))
    if got != tuple(shape):
        raise ValueError(f"{name} must have shape {tuple(shape)}, got {got}")


def check_psd(name: str, x, tol: float = 1e-12) -> None:
    """Each trailing 3x3 matrix symmetric positive semi-definite."""
    if not is_concrete(x):
        return
    v = _values(name, x)
    check_finite(name, v)
    if not np.allclose(v, np.swapaxes(v, -1, -2), rtol=1e-10, atol=tol):
        raise ValueError(f"{name} must be symmetric, got {v}")
    eig = np.linalg.eigvalsh(v)
    scale = max(1.0, float(np.max(np.abs(v)))) if v.size else 1.0
    if np.any(eig < -tol * scale):
        raise ValueError(
            f"{name} must be positive semi-definite (eigenvalues >= 0), got eigenvalues {eig}"
        )


def output_folder_problem(path) -> str | None:
    """Why `path` cannot be an output folder, in a few words, or None where it can: it must
    be a writable folder, or not exist yet below a writable folder (it is then created).

    Arguments:
        path: the folder (str or path-like).

    Returns:
        None, or the reason ("notes.txt is a file, not a folder").
    """
    p = pathlib.Path(path)
    try:
        if p.exists():
            if not p.is_dir():
                return "it is a file, not a folder"
            return None if os.access(p, os.W_OK | os.X_OK) else "the folder is not writable"
        parent = next(a for a in p.parents if a.exists())  # the nearest that exists ('.' or '/' at last)
    except OSError as exc:
        return f"cannot be inspected ({exc.strerror})"
    if not parent.is_dir():
        return f"{parent} is a file, not a folder"
    if not os.access(parent, os.W_OK | os.X_OK):
        return f"cannot be created: {parent} is not writable"
    return None


def check_output_folder(path, name: str = "out") -> pathlib.Path:
    """Raise ValueError, one line naming `name` and the reason, unless `path` can be an
    output folder (`output_folder_problem`); returns it as a path. Called before any work."""
    why = output_folder_problem(path)
    if why:
        raise ValueError(f"{name} {str(path)!r}: {why}")
    return pathlib.Path(path)
