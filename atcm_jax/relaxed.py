"""The differentiable relaxed ATCM step and rollout, for tuning the Morphin weights (SPEC §7).

The relaxed policy
------------------
One relaxed control step is split in two:

* `perceive` runs the step's perception and decisions exactly as `step.step` does (scan,
  clustering, classification against the scan T s earlier, window map, rolling window and
  sub-target, collision prediction, the action CONTINUE / WAIT / MORPHIN / BLOCKED, and the
  geometric terms P, M, dL, W and the blocked flags of every Morphin arc, `morphin.arc_terms`),
  all on ``stop_gradient(pose)``. **The discrete perception decisions (clusters, labels,
  window map, sub-target, scenario and action, which arcs are blocked, the integer arc terms)
  are held fixed in the backward pass**: the gradient is the one of the episode with these
  decisions frozen at the values the forward pass took (`replay_objective` computes exactly
  that function, and the tests check the two gradients agree and match finite differences).
* `act` turns them into the motion. With ``hard=False`` the Morphin arg-min is replaced by
  the soft-min of `morphin.soft_select` (as `morphin.morphin_soft`): arc weights
  ``softmax(-y / tau)``, blocked arcs at the finite ``inf_penalty`` instead of +inf, and the
  weighted curvature (``arc_axis='heading'``: heading target = theta + kappa v_max dt) or the
  weighted heading offset (``'obstacle'``) drives the unicycle. With ``hard=True`` it is the
  arg-min of `morphin.hard_select`, and the relaxed rollout is the hard rollout of
  `step.rollout` (tested). Steering, the unicycle, contact and episode end are the step's; a
  finished episode is frozen with ``jnp.where``.

Gradients flow through the whole ``lax.scan`` rollout, from the weights through the soft
curvature, steering and unicycle to every later pose, and to the objective. The perception
part has no tangent, so reverse mode saves only the small residuals of `act` per step (no
``jax.checkpoint`` is needed; ``checkpoint=True`` is available and recomputes the body).

The objective (a smooth surrogate of the episode's outcome, on the true world: it is the
metric, never read by the policy)
----------------------------------
With ``d_t`` the distance to the goal after step t, ``d0`` at the start, ``c_t`` the true
clearance of the robot disc during step t (`motion.static_distance` / `dynamic_distance`
minus R; frozen at its last value after a collision), over the ``S`` steps of the rollout::

    J = mean_t relu(d_t - goal_tol) / d0                    # progress and time (0 once there)
      + w_final * relu(d_S - goal_tol) / d0                 # final distance
      + w_clear * mean_t softplus((d_safe - c_t) / s)       # clearance (not after a success)

A collision freezes the robot short of the goal with ``c <= 0``, so it keeps paying both the
progress and the clearance terms until the end of the rollout. The same formula evaluated on
the hard rollout is the *hard* objective (`Objective`, `episode_objective(hard=True)`).

Weights are positive through ``eps = exp(u)``. Eq. 16's arg-min is unchanged by scaling all
four weights, and for the soft-min a common scale is the same as a change of tau, so `u` is
taken modulo its mean: ``eps = exp(u - mean(u) + mean(u0))`` keeps the geometric mean of the
initial weights, and tau keeps its meaning during the tuning.

The optimisation loop that uses it (Adam over training worlds, held-out rates, the tuned
parameters file) is `atcm_jax.tune`.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Any

import chex
import jax
import jax.numpy as jnp
import numpy as np

from . import classification as cls
from .morphin import arc_frame, arc_terms, hard_select, soft_select, wrap_offset
from .prediction import BLOCKED, MORPHIN
from .motion import hold_spawns
from .step import RUNNING, SUCCESS, TIMEOUT, command, init_state, move, window_map
from .window import window_frame
from .step import perceive as perceive_step

__all__ = ["Objective", "Ctrl", "PercState", "Percept", "WEIGHT_NAMES", "PAPER_WEIGHTS",
           "weights_of", "log_weights", "eps_of", "params_with", "init", "perceive", "act",
           "episode_objective", "replay_objective", "batch_objectives", "episode_grads",
           "make_loss"]

WEIGHT_NAMES = ("eps1", "eps2", "eps3", "eps4")
PAPER_WEIGHTS = (1.0, 1.0, 1.3, 0.6)


@dataclasses.dataclass(frozen=True)
class Objective:
    """Coefficients of the episode objective (module docstring); lengths in metres."""
    w_final: float = 1.0
    w_clear: float = 0.5
    d_safe: float = 0.1
    softness: float = 0.05


@chex.dataclass(frozen=True)
class Ctrl:
    """The part of the state that the weights move (differentiated): time, steps, pose, last
    command, episode end, last action, and the clearance of the last step (m)."""
    t: chex.Array
    step: chex.Array
    pose: chex.Array
    v: chex.Array
    omega: chex.Array
    done: chex.Array
    outcome: chex.Array
    steps_to_end: chex.Array
    last_action: chex.Array
    clear: chex.Array


@chex.dataclass(frozen=True)
class PercState:
    """What perception carries from step to step (no gradient): window map, rolling window,
    scan ring buffer, PRNG key, the simulator's appearance waits (`step.State.dyn_wait`) and
    the coarse memory (``Params.subtarget = 'memory'``, else None)."""
    perceived: chex.Array
    map_offset: chex.Array
    window_center: chex.Array
    sub_target: chex.Array
    history: cls.History
    key: chex.Array
    dyn_wait: chex.Array
    memory: Any = None


@chex.dataclass(frozen=True)
class Percept:
    """One step's perception output that `act` reads (held fixed in the backward pass):
    sub-target ``[2]``, at_goal, action (before BLOCKED), the threat's centre ``[2]``, the
    arc terms ``[A]`` of `morphin.arc_terms` and phi0, the blocked turn sign, the window
    map's neighbourhood codes (for the step's safety layer), the scenario code and the
    simulator's appearance waits ``[D]`` this step (`motion.hold_spawns`)."""
    target: chex.Array
    at_goal: chex.Array
    action: chex.Array
    obstacle_center: chex.Array
    phi0: chex.Array
    length: chex.Array
    turning: chex.Array
    dist: chex.Array
    entries: chex.Array
    arc_blocked: chex.Array
    offset: chex.Array
    kappa: chex.Array
    turn_sign: chex.Array
    codes: chex.Array
    map_origin: chex.Array
    scenario: chex.Array
    dyn_wait: chex.Array


# ----------------------------------------------------------------------------- weights -----
def weights_of(params) -> tuple:
    return tuple(float(getattr(params, n)) for n in WEIGHT_NAMES)


def log_weights(weights) -> jnp.ndarray:
    w = np.asarray(weights, np.float64)
    if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"tune: weights must be 4 positive numbers (got {weights!r})")
    return jnp.asarray(np.log(w), jnp.float32)


def eps_of(u, u_mean):
    """Positive weights from log-weights, modulo a common scale (module docstring)."""
    return jnp.exp(u - jnp.mean(u, -1, keepdims=True) + u_mean)


def params_with(params, eps, tau=None):
    """`params` with eps1..eps4 (and tau) replaced (traced values allowed)."""
    ch = {n: eps[..., i] for i, n in enumerate(WEIGHT_NAMES)}
    if tau is not None:
        ch["tau"] = tau
    return params.replace(**ch)


# ------------------------------------------------------------------------- relaxed step ----
def _norm(d):
    n2 = jnp.sum(d * d, -1)
    pos = n2 > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, n2, 1.0)), 0.0)


def init(world, params, key):
    """``(Ctrl, PercState)`` before the first step (from `step.init_state`)."""
    s = init_state(world, params, key)
    ctrl = Ctrl(t=s.t, step=s.step, pose=s.pose, v=s.v, omega=s.omega, done=s.done,
                outcome=s.outcome, steps_to_end=s.steps_to_end, last_action=s.last_action,
                clear=jnp.asarray(jnp.inf, jnp.float32))
    ps = PercState(perceived=window_map(s, world.occupancy.shape[-2:], params),
                   map_offset=s.map_offset, window_center=s.window_center,
                   sub_target=s.sub_target, history=s.history, key=s.key,
                   dyn_wait=s.dyn_wait, memory=s.memory)
    return ctrl, ps


def perceive(world, ctrl: Ctrl, ps: PercState, params) -> tuple[PercState, Percept]:
    """The step's perception and decisions (as `step.step`) on ``stop_gradient(pose)``."""
    sg = jax.lax.stop_gradient
    origin, r = world.origin, world.resolution
    pose, t = sg(ctrl.pose), sg(ctrl.t)
    params = sg(params)
    key, k_scan = jax.random.split(ps.key)
    dyn_wait = hold_spawns(world, ps.dyn_wait, pose, t, params)
    world = world.delayed(dyn_wait)
    p = perceive_step(world, pose, t, k_scan, ps.history, ps.perceived, ps.window_center,
                      ps.sub_target, ctrl.step == 0, params, map_offset=ps.map_offset,
                      memory=ps.memory)
    clusters, perc, history, perceived, codes = (p.clusters, p.perception, p.history,
                                                 p.perceived, p.codes)
    origin = p.map_origin                  # the window map's own frame (a local map's)
    _, _, pm, cell = window_frame(params, world.occupancy.shape[-2:])
    mr = r if cell is None else jnp.float32(cell)
    center, target, pred = p.window_center, p.sub_target, p.pred
    at_goal, dist_target = p.at_goal, p.dist_target
    K = params.max_clusters
    idx = jnp.clip(pred.step_index, 0, K - 1)
    dynamic = clusters.mask & (perc.label == cls.DYNAMIC)
    (phi0, _, _, length, turning, dist, entries, arc_blocked, offset, kappa,
     free) = arc_terms(pose, clusters.center[idx], target, p.known, origin, mr,
                       clusters.center, clusters.radius, perc.velocity, dynamic, pm,
                       codes=codes, reach=pm.clear_cells, max_dynamic=params.max_dynamic,
                       check_dist=jnp.where(at_goal, dist_target, jnp.inf))
    pc = Percept(target=target, at_goal=at_goal, action=pred.step_action.astype(jnp.int32),
                 obstacle_center=clusters.center[idx], phi0=phi0, length=length,
                 turning=turning, dist=dist, entries=entries, arc_blocked=arc_blocked,
                 offset=offset, kappa=kappa,
                 turn_sign=jnp.where(kappa[jnp.argmax(free)] < 0, -1.0, 1.0),
                 codes=codes, map_origin=origin, scenario=pred.step_scenario.astype(jnp.int32),
                 dyn_wait=dyn_wait)
    nps = PercState(perceived=perceived, map_offset=p.map_offset, window_center=center, sub_target=target,
                    history=history, key=key, dyn_wait=dyn_wait, memory=p.memory)
    return nps, pc


def act(world, ctrl: Ctrl, pc: Percept, params, hard=False, unsafe=None):
    """Control, motion, contact and episode end of one step from its `Percept` (as
    `step.step`), with the soft Morphin (``hard=False``; may be a traced bool) or the hard one.
    A finished episode stays frozen. Returns ``(Ctrl, unsafe)``: `unsafe` is the decision of
    the step's safety layer (stop: the move would enter the clearance of a perceived cell),
    taken from the window map, or replayed when given."""
    f32, i32 = jnp.float32, jnp.int32
    pose, t = ctrl.pose, ctrl.t
    world = world.delayed(pc.dyn_wait)          # the truth as `perceive` held it back
    terms = (pc.phi0, pc.length, pc.turning, pc.dist, pc.entries, pc.arc_blocked, pc.offset,
             pc.kappa)
    _, blocked, h_heading, h_kappa = hard_select(params, *terms)
    w, _, s_kappa, _ = soft_select(params, *terms)
    hard = jnp.asarray(hard, bool)
    kappa = jnp.where(hard, h_kappa, s_kappa)
    action = jnp.where((pc.action == MORPHIN) & blocked, BLOCKED, pc.action).astype(i32)

    to_target = pc.target - pose[:2]
    d2 = jnp.sum(to_target * to_target)
    dist_target = _norm(to_target)
    tt = jnp.where(d2 > 0, to_target, jnp.array([1.0, 0.0], f32))   # finite atan2 gradient
    heading_target = jnp.arctan2(tt[1], tt[0])
    if params.arc_axis == "heading":
        arc_heading = pose[2] + kappa * params.v_max * params.dt
    else:
        # the centre line from the real pose; the arcs' offsets from it as selected
        _, _, phi0 = arc_frame(pose, pc.obstacle_center, "obstacle")
        off = jnp.where(hard, wrap_offset(h_heading - pc.phi0), jnp.sum(w * pc.offset))
        arc_heading = wrap_offset(phi0 + off)       # (a blocked fan turns in place below)
    v, omega = command(pose, heading_target, dist_target, pc.at_goal, action, arc_heading,
                       pc.turn_sign, ctrl.last_action, ctrl.omega, params)
    new_pose, v, unsafe, d_static, d_dyn, outcome = move(world, pose, t, ctrl.step, v, omega,
                                                         pc.codes, params, unsafe=unsafe,
                                                         map_origin=pc.map_origin)
    t1 = t + params.dt
    R = params.robot_radius
    done = outcome != RUNNING
    new = Ctrl(t=t1, step=ctrl.step + 1, pose=new_pose, v=v, omega=omega, done=done,
               outcome=outcome.astype(i32),
               steps_to_end=jnp.where(done, ctrl.step.astype(i32) + 1, 0).astype(i32),
               last_action=action, clear=jnp.minimum(d_static, d_dyn) - R)
    active = ~ctrl.done
    return jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, ctrl), unsafe


def _terms(world, before: Ctrl, after: Ctrl, params, obj: Objective, d0):
    """Per-step objective terms ``(progress, clearance penalty)`` after a step."""
    prog = jax.nn.relu(_norm(after.pose[:2] - world.goal) - params.goal_tol) / d0
    pen = jax.nn.softplus((obj.d_safe - after.clear) / obj.softness)
    succeeded = before.done & (before.outcome == SUCCESS)
    return prog, jnp.where(succeeded, 0.0, pen)


def _finish(world, params, obj, final, prog, pen, d0, S):
    prog_sum, pen_sum = prog, pen
    final_prog = jax.nn.relu(_norm(final.pose[:2] - world.goal) - params.goal_tol) / d0
    J = prog_sum / S + obj.w_final * final_prog + obj.w_clear * pen_sum / S
    outcome = jnp.where(final.outcome == RUNNING, TIMEOUT, final.outcome)
    return dict(J=J, progress=prog_sum / S, final=final_prog, clearance=pen_sum / S,
                outcome=outcome, steps=jnp.where(final.done, final.steps_to_end, final.step),
                pose=final.pose)


def _d0(world, params):
    return jnp.maximum(_norm(jnp.asarray(world.start, jnp.float32)[:2] - world.goal),
                       2.0 * params.goal_tol)


def episode_objective(world, params, key, num_steps: int, hard=False,
                      objective: Objective = Objective(), record: bool = False,
                      checkpoint: bool = False):
    """Roll one episode out for `num_steps` steps with the relaxed (``hard=False``) or hard
    policy and return its objective terms: dict ``J, progress, final, clearance, outcome
    (SUCCESS / COLLISION / TIMEOUT), steps, pose`` (and ``percepts``, a `Percept` with a
    leading ``[num_steps]`` axis, and ``ctrl0`` with ``record=True``). Differentiable in the
    numeric fields of `params` (eps1..eps4, tau) with perception held fixed."""
    ctrl0, ps0 = init(world, params, key)
    d0 = _d0(world, params)

    def body(carry, _):
        ctrl, ps, prog, pen = carry
        nps, pc = perceive(world, ctrl, ps, params)
        nctrl, unsafe = act(world, ctrl, pc, params, hard)
        nps = jax.tree_util.tree_map(lambda a, b: jnp.where(ctrl.done, b, a), nps, ps)
        dp, dc = _terms(world, ctrl, nctrl, params, objective, d0)
        # the record leaves out the window map's codes (the safety decision is recorded)
        rec = (pc.replace(codes=jnp.zeros((), jnp.int32)), unsafe) if record else None
        return (nctrl, nps, prog + dp, pen + dc), rec

    if checkpoint:
        body = jax.checkpoint(body)
    z = jnp.zeros((), jnp.float32)
    (final, _, prog, pen), pcs = jax.lax.scan(body, (ctrl0, ps0, z, z), None,
                                              length=num_steps)
    out = _finish(world, params, objective, final, prog, pen, d0, num_steps)
    if record:
        out["percepts"], out["unsafe"] = pcs
        out["ctrl0"] = ctrl0
    return out


def replay_objective(world, params, ctrl0: Ctrl, percepts: Percept, unsafe, hard=False,
                     objective: Objective = Objective()):
    """The objective of `episode_objective` with every perception output (and the safety
    layer's decision) replayed from `percepts` and `unsafe` ``[S]`` (recorded with
    ``record=True``): the function whose gradient the relaxed rollout's backward pass
    computes (perception held fixed). Equal to it at the recorded weights."""
    d0 = _d0(world, params)
    S = percepts.target.shape[0]

    def body(carry, xs):
        ctrl, prog, pen = carry
        pc, uns = xs
        nctrl, _ = act(world, ctrl, pc, params, hard, unsafe=uns)
        dp, dc = _terms(world, ctrl, nctrl, params, objective, d0)
        return (nctrl, prog + dp, pen + dc), None

    z = jnp.zeros((), jnp.float32)
    (final, prog, pen), _ = jax.lax.scan(body, (ctrl0, z, z), (percepts, unsafe))
    return _finish(world, params, objective, final, prog, pen, d0, S)


# ----------------------------------------------------------------------------- batches -----
@functools.partial(jax.jit, static_argnames=("num_steps", "objective"))
def batch_objectives(worlds, keys, log_w, u_mean, tau, hard, params, num_steps: int,
                     objective: Objective = Objective()):
    """Episode objectives of a batch: world i with log-weights ``log_w[i]`` (``[B, 4]``),
    temperature ``tau`` and ``hard[i]`` (bool ``[B]``). Returns the dict of
    `episode_objective` with a leading ``[B]`` axis (no gradient)."""
    def one(w, k, u, h):
        p = params_with(params, eps_of(u, u_mean), tau)
        return episode_objective(w, p, k, num_steps, h, objective)
    return jax.vmap(one)(worlds, keys, log_w, hard)


def _episode_J(u, u_mean, tau, world, key, hard, params, num_steps, objective, checkpoint,
               record):
    p = params_with(params, eps_of(u, u_mean), tau)
    r = episode_objective(world, p, key, num_steps, hard, objective, record=record,
                          checkpoint=checkpoint)
    return r["J"], r


def episode_grads(u, u_mean, tau, worlds, keys, params, num_steps: int, hard=None,
                  objective: Objective = Objective(), checkpoint: bool = False,
                  record: bool = True):
    """Per-episode objective and its gradient in the log-weights u ``[4]``: ``(J [B],
    grad [B, 4], out)`` with `out` the dict of `episode_objective` (batched; with
    ``record=True``, the default, it holds the compact percepts for `replay_objective`, a
    few hundred bytes per step). hard: bool ``[B]`` (default all False: the relaxed policy;
    a hard row's gradient is that of the arg-min policy, zero almost everywhere). One
    compiled function per static Params fields, shapes, num_steps and objective: the numeric
    Params fields are traced. (The training, the tests and the benchmark share it.)"""
    B = keys.shape[0]
    hard = jnp.zeros(B, bool) if hard is None else \
        jnp.broadcast_to(jnp.asarray(hard, bool), (B,))
    return _episode_grads(jnp.asarray(u, jnp.float32), jnp.asarray(u_mean, jnp.float32),
                          jnp.asarray(tau, jnp.float32), worlds, keys, hard, params,
                          num_steps=num_steps, objective=objective, checkpoint=checkpoint,
                          record=record)


@functools.partial(jax.jit, static_argnames=("num_steps", "objective", "checkpoint", "record"))
def _episode_grads(u, u_mean, tau, worlds, keys, hard, params, num_steps, objective,
                   checkpoint, record):
    vg = jax.vmap(jax.value_and_grad(_episode_J, has_aux=True),
                  (None, None, None, 0, 0, 0, None, None, None, None, None))
    (J, out), g = vg(u, u_mean, tau, worlds, keys, hard, params, num_steps, objective,
                     checkpoint, record)
    return J, g, out


def make_loss(params, num_steps: int, objective: Objective = Objective(),
              checkpoint: bool = False):
    """``(u, u_mean, tau, worlds, keys, mask) -> (loss, grad [4], J [B], grads [B, 4])``: the
    mean relaxed objective over the episodes with ``mask`` (feasible worlds), its gradient
    in the log-weights u ``[4]``, and the per-episode values and gradients."""
    def vg(u, u_mean, tau, worlds, keys, mask):
        J, g, _ = episode_grads(u, u_mean, tau, worlds, keys, params, num_steps=num_steps,
                                objective=objective, checkpoint=checkpoint)
        m = np.asarray(mask, np.float32)
        n = max(float(m.sum()), 1.0)
        J, g = np.asarray(J), np.asarray(g)
        return float((J * m).sum() / n), (g * m[:, None]).sum(0) / n, J, g
    return vg
