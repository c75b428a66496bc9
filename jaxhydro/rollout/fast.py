"""The fast sampled loop: the plant kernel on scalars, classic RK4 by hand, in `lax.scan`.

The same loop as `reference.simulate_reference` (control every dt, zero-order
hold, RK4 over the period), written for XLA on a CPU:

* the state is a tuple of 3N scalars, so under `jax.vmap` every intermediate of
  the plant is a (B,) array: the batch is the only (and minor) axis;
* everything constant is folded out of the loop: the arm's geometry, the
  actuator coefficients (`kernels.plant.PlantKernel`), and the reference,
  tabulated for the whole horizon before the scan;
* the arm's dynamics are evaluated once per RK4 stage; the load pressure of a
  sample is that of the first stage (which reuses the arm's terms of the sample's
  checks, or, where the rollout is differentiated, runs in the stage loop with the
  other three: `simulate_fast`);
* under `jax.vmap`, a batch of several thousand samples per device runs in tiles, one
  after another (`_in_tiles`), so that each period's buffers stay in the caches;
* RK4 is written out (no solver loop), so forward-mode autodiff works through
  a rollout, and `checkpoint=True` splits each run of steps into about sqrt(n)
  rematerialised segments: reverse-mode memory grows like sqrt(horizon).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jax.ad_checkpoint import checkpoint_name
from jax.custom_batching import custom_vmap
from jax.extend.core import jaxpr_as_fun

from ..kernels.plant import PlantKernel, SpoolKernel
from ..kernels.scalar import materialize, materialize_in_gradient
from ..plant import saturate
from ..utils import batched_like, where
from . import feedback as fb
from .results import Acc, SimResult, Status, bookkeep, sample_check

_map = jax.tree_util.tree_map


_RK4_NODES = (0.0, 0.5, 0.5, 1.0)  # stage i starts at x + node_i * h * k_(i-1)
_RK4_WEIGHTS = (1 / 6, 1 / 3, 1 / 3, 1 / 6)
# what reverse mode keeps of a rematerialised step (`_run`): each RK4 stage's motor jerks
# and the period's P_L (`rk4_period`), so that the step's recomputation runs no stage. Both
# rematerialisations run inside loops, which keep XLA from merging the recomputation with
# the forward pass, so they go without JAX's CSE barriers (`prevent_cse=False`: they would
# only cost compile time)
_JERK, _LOAD_PRESSURE = "rk4_stage_jerk", "rk4_load_pressure"  # `checkpoint_name`s in `rk4_period`
_STEP_SAVES = jax.checkpoint_policies.save_only_these_names(_JERK, _LOAD_PRESSURE)


def rk4_period(kern: PlantKernel | SpoolKernel, x, u, h, first_terms=None):
    """One classic RK4 step of length h under the held input u: (x after h, P_L at x).

    Given `first_terms` (= kern.terms(x), computed for the sample's checks anyway) the
    first stage reuses them and stages 2-4 run as a loop of three; without, all four
    stages run as one loop and P_L is the first stage's. Either way XLA compiles the
    right-hand side once per loop: unrolled stages would each get a copy, and XLA's
    fusion would duplicate work across them. The one loop holds the only copy of the
    arm's closed form in a step, so its programs compile faster, but they run slower (the
    torque is materialised in every stage, and the loop runs four times), so
    `simulate_fast` runs it only where it is differentiated.

    Reverse mode stores each stage's carry, not its intermediates, and recomputes the
    stage (`jax.checkpoint`, nothing saveable; a no-op without differentiation): the
    gradient programs compile faster and store less. Where the step around it is
    rematerialised (`_run`), reverse mode keeps each stage's motor jerks and the one loop's
    P_L (named here, saved by `_STEP_SAVES`): the rest of a stage's k is (thm', thm'') of
    its state, so the recomputed step regains every stage's input from x and the jerks by
    a few multiply-adds and runs no stage; the stages then run twice in a gradient
    (forward, and rematerialised in their backward), not three times."""
    peeled = first_terms is not None
    dtype = jnp.result_type(h, x[0])
    nodes, weights = (jnp.asarray(c[peeled:], dtype) for c in (_RK4_NODES, _RK4_WEIGHTS))

    def stage(i, carry):
        k, total, p_l = carry
        y = materialize_in_gradient(tuple(a + nodes[i] * h * b for a, b in zip(x, k)))  # read by all of rhs
        terms = kern.terms(y)
        if not peeled:  # the torque computed once for the rows, P_L and its selection
            torque = materialize(terms[0])
            terms = (torque, *terms[1:3], kern.load_pressure(*kern.split(y), torque))
            p_l = tuple(where(i == 0, new, old) for new, old in zip(terms[3], p_l))
        k = kern.xdot(y, u, terms)
        return k, tuple(t + weights[i] * b for t, b in zip(total, k)), p_l

    remat = jax.checkpoint(stage, policy=jax.checkpoint_policies.nothing_saveable,
                           prevent_cse=False)  # fmt: skip

    def stage(i, carry):  # k = (thm', thm'', jerk) per joint (`PlantKernel.xdot`); jerks kept
        k, total, p_l = remat(i, carry)
        return kern.name_jerks(k, lambda a: checkpoint_name(a, _JERK)), total, p_l

    if peeled:
        k1 = kern.xdot(x, u, first_terms)
        start = (k1, tuple(_RK4_WEIGHTS[0] * b for b in k1), ())  # P_L is first_terms'
    else:
        # zeros batched (and with tangents) wherever x is, so that the stage loop is batched in
        # one pass (`utils.batched_like`); XLA folds the select
        zeros = tuple(jax.lax.select(jnp.zeros(a.shape, bool), a, jnp.zeros_like(a)) for a in x)
        start = (zeros, zeros, zeros[: kern.n_joints])
    _, total, p_l = jax.lax.fori_loop(0, 4 - peeled, stage, start)
    p_l = first_terms[3] if peeled else tuple(checkpoint_name(a, _LOAD_PRESSURE) for a in p_l)
    return tuple(a + h * t for a, t in zip(x, total)), p_l


def _segment_length(count: int) -> int:
    """The divisor of count nearest sqrt(count) (0 if none lies within a factor 2 of it)."""
    root = math.sqrt(count)
    divisors = [d for d in range(math.ceil(root / 2), math.floor(2 * root) + 1) if count % d == 0]
    return min(divisors, key=lambda d: abs(d - root), default=0)


def _run(step, carry, k_start, count: int, checkpoint: bool):
    """`count` steps from index k_start, outputs dropped.

    Without `checkpoint`, reverse mode stores each step's carry and its RK4 stages' jerks
    and recomputes the rest of the step (`jax.checkpoint`, `_STEP_SAVES`): ~260 B per
    sample and step instead of the ~4.5 KB of every intermediate, and the backward pass
    is faster for it. With `checkpoint`: about sqrt(count) rematerialised segments of
    about sqrt(count) steps, so reverse mode stores O(sqrt(count)) states (besides one per
    saved block, like the records); inside a segment, recomputed in the backward pass,
    each step is rematerialised as above, so the segment stores its steps' carries, not
    their intermediates. The segments tile the count exactly where a divisor allows
    (1000 = 40 x 25, 3000 = 60 x 50); otherwise the last segment runs past the end with
    its extra steps masked out. Either way the step is traced once: a separate remainder
    loop would trace it twice and double the compile time."""
    run = lambda c, ks: jax.lax.scan(step, c, ks)[0]
    remat = jax.checkpoint(step, policy=_STEP_SAVES, prevent_cse=False)
    if not checkpoint:
        return jax.lax.scan(remat, carry, k_start + jnp.arange(count))[0]
    if count < 4:  # short blocks (save_every < 4): each block one rematerialised unit
        return jax.checkpoint(run)(carry, k_start + jnp.arange(count))
    length = _segment_length(count)
    masked = length == 0
    if masked:
        length = max(2, round(math.sqrt(count)))
    number = -(-count // length)
    ks = k_start + jnp.arange(number * length)

    def body(c, k):
        new = remat(c, k)[0]
        return (_map(lambda a, b: where(k < k_start + count, a, b), new, c) if masked else new), None

    @jax.checkpoint
    def segment(c, k_seg):
        return jax.lax.scan(body, c, k_seg)[0], None

    return jax.lax.scan(segment, carry, ks.reshape(number, length))[0]


@eqx.filter_jit
def simulate_fast(plant, controller, reference, x0, max_error, feedback, cfg, spec) -> SimResult:
    """The sampled rollout of `jaxhydro.simulate` on the kernel (`spec`: the arm's `ArmSpec`;
    `feedback`: the loop's `rollout.feedback.Feedback`, or None).

    Two forms of one loop (`rk4_period`): run, the first RK4 stage peeled off the stage
    loop to reuse the arm's terms of the sample's checks (the faster machine code);
    differentiated (`jax.grad`, `jax.jvp`...: a `custom_jvp` whose rule is the jvp of the
    other form), all four stages in one loop, the arm's closed form once per step, less
    for XLA to compile in each of the gradient's copies of the step. The two agree to
    rounding (tested). The scans' carries start batched (`utils.batched_like`), so the
    custom rule adds nothing to the trace."""
    return _dispatch(plant, controller, reference, x0, max_error, feedback, cfg=cfg, spec=spec)


@eqx.filter_custom_jvp
def _dispatch(plant, controller, reference, x0, max_error, feedback, *, cfg, spec):
    run = lambda *args: _rollout(*args, cfg=cfg, spec=spec, one_loop=False)
    return _in_tiles(run, (plant, controller, reference, x0, max_error, feedback))


TILE_PER_DEVICE = 2048  # samples per device beyond which a vmapped rollout runs in tiles


def _in_tiles(fn, args):
    """fn(*args), which under `jax.vmap` runs its batch in tiles of about
    `TILE_PER_DEVICE` samples per local device, one tile after another (`lax.map`), when
    the batch is a multiple of such tiles: each period's (B,) buffers then stay in the
    CPU's caches (`python -m benchmarks throughput` at large batches). Tile i holds the samples i, i + n, i + 2n, ... (n tiles), so that a batch
    sharded in contiguous blocks over the devices is tiled without moving data. The
    rollout is traced once (`jax.make_jaxpr`); `jax.custom_batching.custom_vmap` sees the
    batch size. Only the primal of `_dispatch` is tiled: differentiation takes its
    custom JVP, which never reaches here."""
    dynamic, static = eqx.partition(args, eqx.is_array)
    closed, out_shape = jax.make_jaxpr(lambda d: fn(*eqx.combine(d, static)), return_shape=True)(dynamic)
    call, out_tree = jaxpr_as_fun(closed), jax.tree_util.tree_structure(out_shape)
    run = lambda d: jax.tree_util.tree_unflatten(out_tree, call(*jax.tree_util.tree_leaves(d)))
    tiled = custom_vmap(run)

    @tiled.def_vmap
    def rule(size, in_batched, d):
        (in_batched,) = in_batched  # one per argument of `run`
        devices = jax.local_device_count()
        n = size // (TILE_PER_DEVICE * devices)
        vrun = jax.vmap(run, in_axes=(_map(lambda b: 0 if b else None, in_batched),))
        if n < 2 or size % (n * devices):
            out = vrun(d)
        else:
            split = lambda a: a.reshape(size // n, n, *a.shape[1:]).swapaxes(0, 1)  # [i, j] = b = j n + i
            tiles = _map(lambda a, b: split(a) if b else None, d, in_batched)
            fixed = _map(lambda a, b: None if b else a, d, in_batched)
            out = jax.lax.map(lambda tile: vrun(eqx.combine(tile, fixed)), tiles)
            out = _map(lambda a: a.swapaxes(0, 1).reshape(size, *a.shape[2:]), out)
        return out, _map(lambda _: True, out)

    return tiled(dynamic)


@_dispatch.def_jvp
def _dispatch_jvp(primals, tangents, *, cfg, spec):
    tangents = _batched_tangents(primals, tangents)
    return eqx.filter_jvp(lambda *a: _rollout(*a, cfg=cfg, spec=spec, one_loop=True), primals, tangents)


def _batched_tangents(primals, tangents):
    """The tangents, batched under `jax.vmap` wherever any primal is (times a batched one).

    Gains shared by a batch of plants have unbatched tangents, and reverse mode then sums
    their cotangents over the batch in every step of the backward loop: with the batch split
    over devices, one cross-device all-reduce per step. Batched, each sample's cotangent is
    accumulated in the loop elementwise, and the batch's sum is taken once, after it (the
    transpose of this product): a gradient over a batch split across devices then costs
    what it costs on one device, not a collective per step."""
    one = batched_like(jnp.ones(()), primals)
    scale = lambda t: t * one.astype(t.dtype) if jnp.issubdtype(jnp.result_type(t), jnp.inexact) else t
    return _map(scale, tangents)


def _start(kern, plant, controller, reference, x0, feedback, cfg):
    """The loop's carry at the first sample: the state tuple (the plant's, then the spools at
    rest and closed), the controller's and the feedback's state, the bookkeeping and a blank
    record, batched wherever the arguments are (`utils.batched_like`)."""
    n, dtype = kern.n_joints, x0.dtype
    ng = jnp.stack([c.ng for c in kern.joints])
    x = tuple(x0[i] for i in range(3 * n)) + kern.initial_spools(x0[0])
    z = jnp.zeros((), dtype)
    p_l0 = jnp.stack(kern.terms(x)[3]) if feedback is not None else None
    loop = fb.start(feedback, plant, x0, ng * x0[0::3], p_l0, jnp.asarray(cfg.dt, dtype), ng, cfg.delay, n, z)
    cstate = (controller.init(z, x0, reference), *loop)
    t_final = cfg.n_steps * jnp.asarray(cfg.dt, dtype)
    carry = (x, cstate, jnp.asarray(Status.FINISHED), t_final, Acc.zeros(jnp.stack(kern.split(x)[0])))
    blank = (z, (z,) * (3 * n), (z,) * n, (z,) * n, (z,) * n, jnp.zeros(n, dtype), (z,) * n)  # a record
    return batched_like(carry + (blank,), (plant, controller, reference, x0))


def _rollout(plant, controller, reference, x0, max_error, feedback, *, cfg, spec, one_loop) -> SimResult:
    """`simulate_fast` in one form: the RK4 stages in one loop (`one_loop`) or the first peeled."""
    dtype = x0.dtype
    kern = SpoolKernel.build(plant, spec)  # the state tuple: the plant's 3N, then any spool states
    n = kern.n_joints
    dt = jnp.asarray(cfg.dt, dtype)
    h = dt / cfg.substeps
    ts = jnp.arange(cfg.n_steps + 1) * dt
    xd_tab, jd_tab = jax.vmap(lambda t: controller.desired(t, reference))(ts)
    qref_tab = jax.vmap(lambda t: reference(t)[0])(ts)
    ng = tuple(c.ng for c in kern.joints)
    p_supply = tuple(c.ps * cfg.pressure_limit for c in kern.joints)  # where a run stops (x 1.0: Ps exactly)
    u_max = kern.u_max

    def observe(k, x, cstate, status, t_stop, acc, valid=True, advance=False):
        """Sample k: control, checks, statistics; with `advance` also the period after it
        (`period`). Past the horizon (not `valid`) the sample is taken at k = n_steps
        and nothing is counted."""
        k = k if valid is True else jnp.minimum(k, cfg.n_steps)
        t = k * dt
        cstate, est, pending = cstate
        q = tuple(g * a for g, a in zip(ng, kern.split(x)[0]))
        peeled = not (advance and one_loop)  # else P_L from the period's first RK4 stage
        if peeled or feedback is not None:
            # P_L computed once (`materialize`): it feeds the sensors, the checks, the
            # statistics, the record and the first RK4 stage, and XLA fused its chain (the
            # arm's torque) into each of them
            *arm_terms, p_l = kern.terms(x)
            p_l = materialize(p_l)
        x_seen, est = fb.seen_state(feedback, plant, est, k, jnp.stack(x[: 3 * n]), jnp.stack(q),
                                    jnp.stack(p_l) if feedback is not None else None, dt, jnp.stack(ng))  # fmt: skip
        u_cmd, info, cstate_new = controller.step_desired(cstate, t, x_seen, xd_tab[k], jd_tab[k])
        u_cmd, pending = fb.delayed(pending, tuple(u_cmd[i] for i in range(n)))
        cstate_new = (cstate_new, est, pending)
        u = tuple(saturate(v, u_max) for v in u_cmd)
        if not peeled:
            x_next, p_l_first = period(x, u)
            p_l = p_l_first if feedback is None else p_l
        else:
            x_next = period(x, u, (*arm_terms, p_l))[0] if advance else None
        q_ref = tuple(qref_tab[k, i] for i in range(n))
        err = tuple(a - b for a, b in zip(q, q_ref))
        code = sample_check(x, err, p_l, p_supply, max_error)
        # the statistics per joint as (N,) arrays: one carried buffer (and XLA kernel) per
        # statistic, not per statistic and joint
        alive, status, t_stop, acc = bookkeep(code, t, status, t_stop, acc, jnp.stack(err), jnp.stack(u_cmd),
                                              jnp.stack(p_l), u_max, valid)  # fmt: skip
        record = (t, x[: 3 * n], q, q_ref, u, info.sigma, p_l)
        return record, alive, x_next, cstate_new, status, t_stop, acc

    def period(x, u, terms=None):
        """x after one control period under the held input u, and P_L at x (`terms`:
        the arm's at x, for the peeled first stage)."""
        x, p_l = rk4_period(kern, x, u, h, terms)
        if cfg.substeps > 1:
            sub = lambda _, y: rk4_period(kern, y, u, h, None if one_loop else kern.terms(y))[0]
            x = jax.lax.fori_loop(1, cfg.substeps, sub, x)
        return x, p_l

    def step(carry, k):
        """Sample k and the period after it; the sample's record is kept when k
        starts a block of save_every periods."""
        x, cstate, status, t_stop, acc, saved = carry
        valid = k <= cfg.n_steps if final_in_loop else True
        record, alive, x_next, cstate_new, status, t_stop, acc = observe(k, x, cstate, status, t_stop, acc, valid, True)
        keep = lambda new, old: where(alive, new, old)  # freeze a failed run
        starts = jax.lax.rem(k, cfg.save_every) == 0
        saved = _map(lambda r, old: where(starts, r, old), record, saved)
        return (_map(keep, x_next, x), _map(keep, cstate_new, cstate), status, t_stop, acc, saved), None

    def block(carry, k0):
        carry = _run(step, carry, k0, cfg.save_every, cfg.checkpoint)
        return carry, carry[-1]

    # The final sample (k = n_steps) is the first step of one more block, whose other steps
    # are masked out, where they waste at most 1 % of the periods: `observe` is then traced
    # once (the Monte Carlo chunk program: a quarter fewer equations, a fifth less HLO).
    # Otherwise (save_every near n_steps) it is observed after the scan.
    final_in_loop = (cfg.save_every - 1) * 100 <= cfg.n_steps
    n_blocks = cfg.n_steps // cfg.save_every + final_in_loop
    carry = _start(kern, plant, controller, reference, x0, feedback, cfg)
    carry, records = jax.lax.scan(block, carry, jnp.arange(n_blocks) * cfg.save_every)
    x, cstate, status, t_stop, acc, _ = carry
    if not final_in_loop:
        final, _, _, _, status, t_stop, acc = observe(cfg.n_steps, x, cstate, status, t_stop, acc)
        records = _map(lambda a, b: jnp.concatenate([a, jnp.asarray(b)[None]]), records, final)
    t, xs, q, q_ref, u, sigma, p_l = (jnp.stack(a, -1) if isinstance(a, tuple) else a for a in records)
    return SimResult(
        t=t, x=xs, q=q, q_ref=q_ref, u=u, sigma=sigma, load_pressure=p_l,
        status=status, t_stop=t_stop, summary=acc.summary(plant.input_limit),
    )  # fmt: skip
