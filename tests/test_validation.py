"""Bad input raises a clear error naming the parameter and its range, before any
computation; under tracing the checks step aside."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxhydro as jh


@pytest.mark.parametrize(
    "kw, match",
    [
        (dict(m2=-1.0), r"m2 must be finite and in \[0, inf\) kg"),
        (dict(l3=float("nan")), r"l3 must be finite"),
        (dict(d1=float("inf")), r"d1 must be finite"),
        (dict(Vt=0.0), r"Vt must be finite and in \(0, inf\) m\^3"),
        (dict(beta_e=-1e9), r"beta_e must be finite and in \(0, inf\) Pa"),
        (dict(Ps=float("nan")), r"Ps must be finite"),
        (dict(n_g=1.5), r"n_g must be finite and in \(0, 1\]"),
        (dict(n_g=0.0), r"n_g must be finite and in \(0, 1\]"),
        (dict(n_g=[0.1, 0.1]), r"n_g must be a scalar or have shape \(3,\)"),
        (dict(U_max=0.0), r"u_max must be in \(0, inf\] V"),
        (dict(Jm=[2e-3, -1e-3, 2e-3]), r"Jm must be finite and in \(0, inf\)"),
        (dict(payload=-2.0), r"payload must be finite and in \[0, inf\) kg"),
        (dict(Izz1=-0.1), r"Izz1"),
    ],
)
def test_bad_parameters(kw, match):
    with pytest.raises(ValueError, match=match):
        jh.default_plant(**kw)


def test_unknown_parameter_lists_allowed():
    with pytest.raises(TypeError, match="unknown parameter.*allowed"):
        jh.default_plant(bulk_modulus=1e9)


def test_inertia_not_psd():
    arm = jh.anthropomorphic_arm()
    inertia = jnp.asarray(arm.link_inertia)  # built from host values: a NumPy array
    bad = inertia.at[1].set(jnp.diag(jnp.array([1.0, -0.5, 1.0])))
    with pytest.raises(ValueError, match="link_inertia must be positive semi-definite"):
        jh.Arm(**{**vars(arm), "link_inertia": bad})
    with pytest.raises(ValueError, match="link_inertia must be symmetric"):
        jh.Arm(**{**vars(arm), "link_inertia": inertia.at[1, 0, 1].set(0.3)})


def test_wrong_shapes(plant0):
    with pytest.raises(ValueError, match=r"q must have shape \(3,\)"):
        jh.mass_matrix(plant0, jnp.zeros(2))
    with pytest.raises(ValueError, match=r"x must have shape \(9,\)"):
        jh.plant_rhs(plant0, jnp.zeros(6), jnp.zeros(3))
    with pytest.raises(ValueError, match=r"u must have shape \(3,\)"):
        jh.plant_rhs(plant0, jnp.zeros(9), jnp.zeros(4))
    with pytest.raises(ValueError, match=r"q_bar must have shape \(3,\)"):
        jh.nominal_model(plant0, jnp.zeros(4), 0.0)


def test_checks_do_not_break_tracing():
    """Under jit/vmap/grad values are tracers: the checks are skipped, not fatal."""
    f = jax.jit(lambda m2: jh.mass_matrix(jh.default_plant(m2=m2), jnp.zeros(3))[1, 1])
    assert np.isfinite(f(12.0))
    g = jax.grad(lambda m2: jh.mass_matrix(jh.default_plant(m2=m2), jnp.zeros(3))[1, 1])(12.0)
    np.testing.assert_allclose(g, 0.3**2 + 0.6**2 / 12, rtol=1e-12)
    out = jax.vmap(lambda b: jh.default_plant(beta_e=b).actuators.beta_e[0])(jnp.array([1e9, 2e9]))
    np.testing.assert_allclose(out, [1e9, 2e9])
