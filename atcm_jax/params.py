"""`Params`: every parameter of SPEC.md, with the paper's values (or SPEC's defaults).

Two kinds of field:

* **static** fields change array shapes (number of beams, K, D, arcs, samples, ring-buffer
  length, grid shape of generated worlds, and every length that is turned into a count of
  cells: the map resolution, the window radius, the sensor range, the reaches of the clearance
  and contact tests) or program structure (flags). They are pytree *aux data*: changing one
  recompiles.
* **numeric** fields are pytree *leaves*: they are traced under `jit`, so a new value reuses
  the compiled function, and `jax.vmap` can sweep them
  (``jax.vmap(lambda lam: scan(w, pose, 0., p.replace(lam=lam)))(lams)``).

**Lengths are in metres** (the paper's values converted at its r = 0.5 m; SPEC §0). Counts of
cells are derived, static, from a length and a grid (`docs/resolution.md`):

* on the **map grid** (``resolution``, the map's own r): ``rw`` = window radius in cells,
  ``scan_cells`` = sensor range in cells (the scanner's crossings, the window map's cleared
  square), ``clear_cells`` (the clearance test's reach), ``patch_cells`` (the contact test's
  patch), Morphin's ``W`` (free -> occupied steps of the window map; with
  ``entries_grid = 'reference'`` of its blocks of ``entries_pool`` cells a side, about
  ``ref_cell``);
* on the **reference grid** (``ref_cell``, default 0.5 m, the paper's grid, origin at the
  map's origin) whatever the map's resolution: what SPEC counts "in grids" for perception and
  for the arc costs, so that the paper's thresholds and weights keep their meaning: the point
  cells, areas S_k and 3 x 3 templates of Eqs. 7-9, delta of Eqs. 10/11 and theta_delta (given
  in metres, compared as theta_delta / ref_cell), the cluster radius floor ref_cell / 2, P and
  Delta L of Eq. 16; ``ref_rw`` = window radius in reference cells.

A run binds its Params to its map's resolution (`Params.for_resolution`, done by `scan`,
`rollout`, `rollout_batch`, `run_episode` and `evaluate` when the world is concrete), so a
batch of one resolution compiles once. Old parameter files (``rw`` and ``range_cells`` in cells,
``theta_delta`` in cells) are converted on load at their ``resolution``.

Validation runs on construction and on `replace` for concrete values; traced values (inside
`jit`/`vmap`) are not checked.
"""
from __future__ import annotations

import dataclasses
import json
import math
from typing import Any

import jax
import numpy as np

__all__ = ["Params", "STATIC_FIELDS", "NUMERIC_FIELDS", "PAPER_RULES"]


def _static(default, doc: str):
    return dataclasses.field(default=default, metadata={"static": True, "doc": doc})


def _num(default, doc: str):
    return dataclasses.field(default=default, metadata={"static": False, "doc": doc})


@dataclasses.dataclass(frozen=True)
class Params:
    # ------------------------------------------------------------------ static (shapes) ----
    n_beams: int = _static(361, "laser beams per scan (SPEC §2: 361)")
    resolution: float = _static(0.5, "r, metres per cell of the map (paper 0.5); built-in and "
                                "generated worlds use it, a run on a loaded map binds it to the "
                                "map's own (Params.for_resolution)")
    window_radius: float = _static(4.0, "rolling-window radius (m; paper: 8 cells of 0.5 m)")
    sensor_range: float | None = _static(
        None, "sensor range rho_max (m); None means window_radius (SPEC §2)")
    ref_cell: float = _static(0.5, "the reference grid (m per cell; the paper's 0.5 m grid) on "
                              "which SPEC's counts in cells are taken at any map resolution: "
                              "point cells, S_k, the 3x3 templates of xi, delta, P, Delta L")
    clearance_reach: float = _static(0.5, "largest clearance (m) the window-map clearance test "
                                     "is exact for (R + margin must not exceed it); "
                                     "ceil(clearance_reach / r) cells are examined")
    contact_reach: float = _static(0.5, "largest R + v_max*dt (m) the swept contact test is "
                                   "exact for; a patch of ceil(contact_reach / r + 1/2) cells "
                                   "each side of the robot's cell is examined")
    max_clusters: int = _static(32, "K, clusters per scan (SPEC §3)")
    max_dynamic: int = _static(8, "D, dynamic obstacles per world (SPEC §1)")
    n_arcs_half: int = _static(10, "m: Morphin evaluates 2m+1 arcs (SPEC §7)")
    arc_samples: int = _static(16, "S, samples per Morphin arc (SPEC §7)")
    boundary_samples: int = _static(72, "window-boundary samples for the sub-target (SPEC §8)")
    history_len: int = _static(16, "ring buffer of past scans; needs T/dt <= history_len")
    grid_shape: tuple = _static((20, 20), "(H, W) of built-in and generated worlds (paper 20x20)")
    clearing: bool = _static(True, "beams clear perceived cells they pass through (SPEC §1)")
    smooth_motion: bool = _static(False, "smooth obstacle velocity over the track (SPEC §5)")
    arc_axis: str = _static("heading", "Morphin fan axis: 'heading' (the robot's heading, which "
                            "is the centre line when the robot faces the obstacle, as the paper "
                            "assumes) or 'obstacle' (SPEC §7's literal centre line)")
    entries_grid: str = _static(
        "reference", "grid of Morphin's W (Eq. 16: free -> occupied steps from an arc's end to the "
        "sub-target): 'map', the window map's own cells; 'reference', blocks of "
        "`entries_pool` x `entries_pool` window-map cells (about ref_cell a side), occupied "
        "where any of their cells is: W counted as on the paper's grid at any resolution "
        "(the same on a grid of ref_cell), and entries_pool^2 times fewer grid lines crossed")
    window_map: str = _static(
        "auto", "the window map's grid (SPEC §1): 'full', the world's shape; 'local', a "
        "fixed square around the rolling window's centre (`local_map_cells` a side, memory "
        "independent of the map's area), shifted when a window is built; 'auto': 'local' "
        "where it has fewer cells than the world")
    window_cell: float | None = _static(
        None, "cell (m) of a local window map: None, the map's own resolution; a coarser cell "
        "(e.g. 0.1 on a 0.03 m map) makes the window map's cells and its per-step work "
        "(window_cell / r)^2 times fewer, at the price of marking a perceived obstacle on "
        "the coarse cells it falls in (a full window map always uses the map's cells)")
    scan_tables: bool = _static(
        True, "the rollouts build the scanner's run-length tables (scan.fine_tables) once "
        "per map before the time loop and scan fine maps (a range of at least "
        "scan.FINE_MIN_CELLS cells) with them: the same ranges, faster; False: every grid "
        "crossing is tested in every scan (coarser maps always are)")
    subtarget: str = _static(
        "memory", "sub-target rule (default 'memory', measured: docs/failure_modes.md, Sessions "
        "10-11): 'euclid' (SPEC §8, the paper's: the free window-boundary point nearest "
        "the goal) or 'wavefront' (the free boundary point on the shortest path from the "
        "window centre to the goal over the perceived map, unknown counted free, occupied "
        "cells inflated by R + margin: window.wavefront_sub_target) or 'memory' (the free "
        "window-boundary point of least path length window centre -> point -> goal over the "
        "coarse memory of the whole map, atcm_jax.memory.memory_sub_target)")
    memory_cell: float = _static(
        0.25, "subtarget='memory': cell (m) of the per-robot coarse occupancy memory of the "
        "whole map (never finer than the map's resolution), marked and cleared from every "
        "scan like the window map, unknown counted free")
    memory_sweeps: int = _static(
        16, "subtarget='memory': relaxation sweeps per step of the memory's goal-distance "
        "field (warm-started from the last step's, so it follows changes of the memory a "
        "few cells per sweep)")
    horizon_static_only: bool = _static(
        False, "arc_check_frac / arc_check_m shorten only the arcs' check against the window "
        "map; a dynamic obstacle's predicted position blocks an arc anywhere along it "
        "(False: the horizon applies to both, as before)")
    arc_fallback: bool = _static(
        True, "when every Morphin arc of the paper's fan is blocked, score a second fan of "
        "tighter, shorter-checked arcs (curvature up to fallback_kappa_factor / window "
        "radius, the window map checked on the first fallback_check_frac of each arc, a "
        "dynamic obstacle's path on all of it) and steer along its best free arc before "
        "turning in place (doors and clutter that the paper's 4 m arcs cannot pass); False: "
        "the paper's fan only (Params.paper())")
    fallback_rule: str = _static(
        "cheaper_calm", "arc_fallback: when the second fan steers: 'blocked' (only when every "
        "arc of the paper's fan is blocked), 'cheaper' (also when its best free arc costs "
        "less, Eq. 16, than the paper's best) or 'cheaper_calm' (default, measured: "
        "docs/failure_modes.md, Session 15: as 'cheaper' while no cluster of the last "
        "history_len scans was DYNAMIC, else as 'blocked')")
    safety_hard_m: float = _num(
        0.025, "hard guard of the safety layer (m): a translation that would end within R + "
        "safety_hard_m of a perceived cell is stopped even when the robot is already within "
        "R + margin / 2 of one (the soft guard lets such a robot move, so that it is never "
        "pinned; without the hard guard it may then drive into the cell; default measured: "
        "docs/failure_modes.md, Session 13). 0: off (Params.paper())")
    safety_feedback: bool = _static(
        True, "a continue / Morphin step that the safety layer stops turns in place as a "
        "blocked step (and starts a committed turn) instead of standing with its heading "
        "command; False: the stop is silent")
    evade: bool = _static(
        True, "evasion (atcm_jax.evasion, issue 15): when the step's planned command, held, "
        "meets a moving obstacle's constant-velocity path within evade_steps, steer to the "
        "safe heading nearest the goal's (or stand, or take the largest clearance) instead; "
        "movers are DYNAMIC clusters and NEW ones moving by early_speed since T/4 ago")
    evade_reverse: bool = _static(
        False, "evasion: the candidate headings behind the robot (more than 90 deg off) are "
        "driven backward, the rear turning toward them (motion.steer_reversible), so a mover "
        "from the side or behind is left at once instead of after a turn in place; False: "
        "every candidate drives forward")
    evade_rank: str = _static(
        "goal", "evasion: which safe candidate heading the rule takes: 'goal' (the one nearest "
        "the goal's) or 'turn' (the one the robot turns least to reach, so that it moves "
        "sooner; then the goal's)")
    intrusion: bool = _static(
        True, "evasion (default measured: docs/failure_modes.md, Session 21): a cluster "
        "within intrusion_range whose points lie where the beams of the scan T/4 back passed "
        "freely (at least intrusion_points of them, and intrusion_frac of its points, "
        "intrusion_m or more short of those beams' ranges) has moved there: a mover for the "
        "evasion rule before Eqs. 10-15 or early motion can tell, at the rate it came toward "
        "that scan's pose (its label is unchanged); the ring buffer then keeps each scan's "
        "ranges (float16)")
    unmap_movers: bool = _static(
        False, "window map (SPEC §1 marks the points of STATIC and NEW clusters): with the "
        "evasion on, the points of NEW clusters that it takes for movers (early motion, "
        "intrusion within intrusion_range) are not marked either, as DYNAMIC ones are not: "
        "a mover seen before Eqs. 10-15 can call it DYNAMIC is evaded, not mapped as a wall "
        "that blocks every arc (measured: docs/failure_modes.md, Session 28); False: the "
        "paper's marking")
    blocked_escape: bool = _static(
        True, "blocked escape (atcm_jax.evasion.escape, issue 15): a blocked step (every "
        "Morphin arc blocked) with no moving threat, once the committed turn has turned "
        "escape_turn_deg in place, drives toward the heading nearest the goal's along which "
        "the robot can move escape_m within escape_steps, instead of turning on")
    evade_plan: str = _static(
        "held", "evasion: the path the step's plan is scored on: 'held' (its command held for "
        "evade_steps) or 'steered' (the controller steering to the plan's heading, as the "
        "candidates are driven: a turn toward a mover's path counts as the path it leads to)")
    evade_guard: str = _static(
        "soft", "evasion / blocked escape: the safety layer their candidate paths are "
        "driven under: 'soft' (the soft guard only: a step ending within R + margin / 2 of "
        "a perceived cell stops the path when it began outside that band) or 'hard' (also "
        "the hard guard: a step ending within R + safety_hard_m of one, as step.safety_stop)")
    ghost_slots: int = _static(8, "evasion: slots for movers out of view (evade_persist_s); "
                               "0: none, the rule is not compiled (8 measured)")
    ghost_view: str = _static(
        "near", "evasion: a remembered mover (evade_persist_s) whose extrapolated centre the "
        "field of view now covers: 'drop' (it would be in the scan if it were there) or "
        "'near' (kept while a cluster of this scan, of any label, lies within ghost_gate of "
        "it: a mover that the scan shows but no longer calls a mover, STATIC or NEW without "
        "early motion, is still evaded)")
    ghost_dedupe: bool = _static(
        False, "evasion: a remembered mover within ghost_gate of a mover this step stores is "
        "dropped (the new sighting supersedes it; without this every step's copy of a mover "
        "in view takes a slot, and ghost_slots fill with copies of the movers in view while "
        "those out of view are forgotten early)")
    ghost_from: str = _static("movers_busy", "evasion: which movers persist out of view: 'movers' "
                              "(DYNAMIC clusters and NEW ones with early motion), 'dynamic', "
                              "or 'movers_busy' ('movers' while a cluster of the last "
                              "history_len scans was DYNAMIC, else 'dynamic': early motion "
                              "alone, as of a newly seen wall, is not remembered where nothing "
                              "has been seen to move)")
    escape_steps: int = _static(5, "blocked escape: control steps a candidate heading is "
                                "driven (1 s at dt 0.2 s)")
    evade_steps: int = _static(20, "control steps the evasion rule looks ahead (4 s at dt "
                               "0.2 s)")
    evade_directions: int = _static(16, "headings the evasion rule compares (evenly spaced "
                                    "from the goal's), besides standing still")

    # ------------------------------------------------------------------ numeric (traced) ----
    # scanner, SPEC §2
    fov_start_deg: float = _num(-90.0, "angle of beam 0 relative to the heading (deg)")
    beam_step_deg: float = _num(0.5, "angular step between beams, also dphi of Eq. 3 (deg)")
    noise_std: float = _num(0.0, "Gaussian range noise sigma_rho (m)")
    dropout: float = _num(0.0, "probability that a beam returns NaN")
    spawn_hold: float = _num(
        0.5, "simulator (the world, not the robot): a dynamic obstacle whose t_on comes while "
        "the robot's disc is within this clearance (m) of the obstacle's body at its spawn "
        "point appears only once the robot has left (its whole timeline waits, step by step; "
        "the random worlds' own spawn gap, which they check against the robot's nominal "
        "schedule only); negative: appearances never wait")
    # clustering, SPEC §3
    lam: float = _num(1.2, "lambda of Eq. 3 (paper)")
    theta0: float = _num(0.1, "additive term of the breakpoint threshold (m); SPEC's 0 splits "
                         "discs and oblique walls into single points (benchmarks/RESULTS.md)")
    min_points: int = _num(1, "clusters with fewer points are dropped")
    gamma_delta: float = _num(0.5, "gamma_delta of Eq. 10 (paper)")
    gamma_eta: float = _num(0.5, "gamma_eta of Eq. 10 (paper)")
    # classification, SPEC §4
    theta_s1: float = _num(0.30, "theta_sigma1: below it a cluster is new (paper)")
    theta_s2: float = _num(0.70, "theta_sigma2: above it a cluster is static (paper)")
    theta_delta: float = _num(0.2, "theta_delta, centre distance (m; paper: 0.4 cells of "
                              "0.5 m), compared in reference cells")
    theta_xi: float = _num(0.5, "theta_xi, coincidence threshold (paper)")
    T: float = _num(2.0, "comparison interval T (s), a multiple of dt")
    motion_gate: float = _num(0.5, "track check (m): a dynamic cluster is NEW unless the scan "
                              "T/2 earlier, where it could see the midpoint of the estimated "
                              "motion, has a cluster centre this close to it; 0: off")
    track_halfway: bool = _static(
        True, "track check: the supporting cluster centre of the scan T/2 earlier must also "
        "be nearer the midpoint than either end of the motion (half-way, not still at the "
        "partner's place or already at the cluster's)")
    # robot, SPEC §1
    robot_radius: float = _num(0.2, "R, robot disc radius (m)")
    v_max: float = _num(0.5, "maximum speed (m/s)")
    omega_max: float = _num(math.pi / 2, "maximum yaw rate (rad/s)")
    dt: float = _num(0.2, "control period (s)")
    goal_tol: float = _num(0.25, "success radius around the goal (m)")
    max_steps: int = _num(600, "timeout in control steps")
    # collision prediction, SPEC §6
    margin: float = _num(0.1, "safety margin added to R + obstacle radius (m)")
    horizon: float = _num(5.0, "prediction horizon t_h (s)")
    head_on_deg: float = _num(30.0, "tolerance for head-on / same-direction (deg)")
    wait_safe: bool = _static(
        True, "a WAIT decision stands only if no moving obstacle would reach the robot "
        "standing still within the horizon; otherwise the most urgent MORPHIN threat decides "
        "(SPEC §6 ranks threats by urgency alone: the robot can wait for one crossing obstacle "
        "in the path of another)")
    # Morphin, SPEC §7
    kappa_max_factor: float = _num(2.0, "kappa_max = factor / window_radius (1/m)")
    eps1: float = _num(1.0, "epsilon_1 of Eq. 16, weight of P (paper)")
    eps2: float = _num(1.0, "epsilon_2 of Eq. 16, weight of M (paper)")
    eps3: float = _num(1.3, "epsilon_3 of Eq. 16, weight of Delta L (paper)")
    eps4: float = _num(0.6, "epsilon_4 of Eq. 16, weight of W (paper)")
    # livelock rules beyond the paper (docs/failure_modes.md)
    turn_commit_deg: float = _num(180.0, "committed turn: once a blocked step picks a side, "
                                  "every non-translating continue / Morphin / blocked step "
                                  "turns that way until the robot has turned this far (deg, "
                                  "net) or moved turn_commit_m; 0: off (the paper's memory "
                                  "lasts only over consecutive blocked steps)")
    turn_commit_m: float = _num(0.5, "translation (m) that ends a committed turn")
    turn_commit_creep: float = _num(0.5, "under a committed turn, a continue / Morphin step "
                                    "slower than this fraction of v_max counts as not "
                                    "translating (a turn toward a sub-target far to the side "
                                    "creeps at v_max cos(error))")
    progress_s: float = _num(20.0, "progress monitor: when the robot has come no closer to "
                             "the goal (by progress_m) for this long (s), it recovers: it "
                             "drives for recover_s toward the freest direction of its window "
                             "map; 0: off")
    memory_clearance: float = _num(0.0, "subtarget='memory': a coarse-memory cell is passable "
                                   "when its centre is farther than this (m) from every "
                                   "occupied memory cell (0: the occupied cells themselves; "
                                   "at most memory_cell)")
    memory_wall_cost: float = _num(0.5, "subtarget='memory': extra path length (m) of entering "
                                   "a memory cell next to an occupied one")
    progress_m: float = _num(0.25, "approach (m) that counts as progress for progress_s")
    recover_s: float = _num(4.0, "duration of a recovery drive (s)")
    arc_check_frac: float = _num(1.0, "fraction of each arc, from the robot, that must be free "
                                 "(SPEC §7: the whole arc to the window boundary)")
    fallback_kappa_factor: float = _num(12.566, "arc_fallback: the fallback fan's kappa_max "
                                        "= factor / window radius (1/m; 4 pi: pi 1/m at 4 m)")
    fallback_check_frac: float = _num(0.35, "arc_fallback: fraction of each fallback arc, from "
                                      "the robot, checked against the window map")
    arc_check_m: float = _num(0.0, "clearance horizon: only arc samples within this arc "
                              "length (m) of the robot must be free (0: off, SPEC §7's whole "
                              "arc)")
    early_speed: float = _num(0.3, "evasion: a NEW cluster whose nearest non-STATIC cluster "
                              "of the scan T/4 back is this fast (m/s) away is a mover for "
                              "the evasion rule (its label stays NEW); 0: only DYNAMIC ones")
    evade_hold_s: float = _num(1.0, "evasion: after an evasion step that drives off, keep "
                               "steering to its heading for this long (s) while that path "
                               "keeps evade_margin from the movers in view and the safety "
                               "layer lets it move (a mover that the turn put out of the field "
                               "of view is not forgotten at once); 0: off")
    evade_persist_s: float = _num(4.0, "evasion: a mover (DYNAMIC, or NEW with early motion) "
                                  "that leaves the field of view is extrapolated at its last "
                                  "velocity for this long (s) and evaded as if seen; dropped "
                                  "once the field of view should show it again; 0: off "
                                  "(4 s against 2 s measured: docs/failure_modes.md, Session 25)")
    escape_turn_deg: float = _num(15.0, "blocked escape: only once the robot has turned "
                                  "this far (deg) in place under the committed turn and is "
                                  "still blocked")
    escape_hold_s: float = _num(1.0, "blocked escape: after an escape begun by the turn "
                                "rule, later blocked steps escape at once, without turning "
                                "escape_turn_deg in place first, for this long (s) (the reset "
                                "commitment would otherwise turn in place every other step); "
                                "0: off")
    escape_m: float = _num(0.3, "blocked escape: least distance (m) a heading must let the "
                           "robot drive within escape_steps")
    escape_early_speed: float = _num(0.0, "blocked escape: NEW clusters that moved this fast "
                                     "(m/s) since the scan T/4 back count as movers in the "
                                     "escape's check, at their early-motion velocity (the "
                                     "escape only, unlike early_speed; 0: off)")
    escape_new_speed: float = _num(0.0, "blocked escape: a NEW cluster (not yet known to "
                                   "move or stand) may be anywhere within this speed (m/s) "
                                   "times t of where it was seen; an escape heading must keep "
                                   "evade_margin from that disc over escape_steps (0: off)")
    ghost_busy_scans: int = _num(3, "evasion, ghost_from 'movers_busy': the fewest scans of "
                                 "the last history_len with a DYNAMIC cluster that make the "
                                 "buffer busy (every mover remembered; 1: any one, as "
                                 "fallback_rule 'cheaper_calm' has it)")
    ghost_gate: float = _num(0.5, "evasion, ghost_view 'near': greatest distance (m) from "
                             "a remembered mover's extrapolated centre to a cluster centre "
                             "of this scan that keeps it")
    intrusion_m: float = _num(0.05, "intrusion: least distance (m) a point must lie short of "
                              "the range the scan T/4 back measured toward it (the least of "
                              "the three beams nearest its bearing)")
    intrusion_range: float = _num(1.0, "intrusion: only clusters whose centre lies within this "
                                  "distance (m) of the robot are movers for the evasion rule "
                                  "(farther ones are left to Eqs. 10-15 and the paper's "
                                  "answers; inf: all)")
    intrusion_points: int = _num(2, "intrusion: fewest intruding points of a cluster")
    intrusion_frac: float = _num(0.3, "intrusion: least fraction of a cluster's points that "
                                 "intrude")
    evade_margin: float = _num(0.1, "evasion: clearance (m) beyond R_s that makes a candidate "
                               "path safe")
    evade_tail_s: float = _num(0.0, "evasion: each candidate path (and the hold's) is also "
                               "judged standing at its end for this long (s) after the "
                               "evade_steps horizon, the movers going on: a heading that flees "
                               "along a faster mover's path, or ends in it, is not safe; it "
                               "changes which candidate is taken, not when the rule acts; "
                               "0: off")
    tau: float = _num(0.1, "soft-min temperature of the differentiable Morphin")
    inf_penalty: float = _num(1.0e3, "finite stand-in for an infinite arc cost (soft variant)")

    # ------------------------------------------------ motion estimation beyond the paper ----
    # measured in docs/perception.md; Params.paper() turns them all off
    association: str = _static(
        "gated_one_to_one", "comparison partner of a cluster: 'argmax' (Eq. 12 over all "
        "comparison clusters), 'gated' (Eq. 12 over the feasible ones: centre within "
        "obstacle_v_max*T + "
        "assoc_slack), 'gated_one_to_one' (feasible, and each comparison cluster partners at "
        "most one cluster, assigned greedily by Eq. 10's sigma)")
    center_fit: str = _static(
        "circle", "centre the motion (Eq. 13) is measured between: 'polar' (Eq. 6), 'circle' "
        "(algebraic circle fit to the cluster's points, Eq. 6 where the fit is unusable)")
    obstacle_v_max: float = _num(1.0, "fastest obstacle speed the gated association allows "
                                 "(m/s)")
    assoc_slack: float = _num(0.3, "extra partner distance the gate allows for centre shifts "
                              "as the view changes (m)")
    fit_radius_max: float = _num(0.6, "a circle fit with a larger radius (a flat arc: a wall or "
                                 "a box face) is unusable (m)")
    fit_min_points: int = _num(5, "a circle fit needs at least this many points")
    assoc_predict: bool = _static(
        True, "gated association: a comparison cluster that was DYNAMIC is scored (Eq. 10) at "
        "its centre moved on by its velocity times T (the raw pair's sigma and delta still "
        "feed Fig. 4)")
    assoc_decisive: bool = _static(
        True, "gated_one_to_one: only a pair whose Fig. 4 outcome is STATIC or DYNAMIC claims "
        "its comparison cluster; a pair that leaves the cluster NEW whatever its partner (no "
        "evidence in the comparison scan, sigma < theta_s1, or a rejected static partner) "
        "does not take an obstacle's past from it")
    reject_static_partner: bool = _static(
        True, "a cluster whose comparison partner was labelled STATIC in its own scan is NEW, "
        "not DYNAMIC (a wall next to an obstacle that has just come into view is not its past)")
    reject_present_partner: bool = _static(
        True, "a cluster whose comparison partner is still there - a point of the current "
        "scan outside the cluster lies within present_radius of the partner's centre - is NEW, "
        "not DYNAMIC (what was at the partner's place T ago has not moved away: structure, not "
        "this obstacle's past)")
    present_radius: float = _num(0.15, "reject_present_partner: a current point this close "
                                 "to the partner's centre (Eq. 6) means it is still there (m)")
    assoc_chain: bool = _static(
        True, "a DYNAMIC pair must lie on one chain of step-to-step associations: each "
        "cluster takes the chain id of the cluster of the previous control step whose centre "
        "is nearest (greedy one-to-one, within chain_gate), else a fresh one; a cluster whose "
        "comparison partner is on another chain is NEW, not DYNAMIC (a mover that has just come "
        "into view is not the past of whatever was near it T ago)")
    chain_gate: float = _num(0.5, "assoc_chain: the farthest a cluster centre moves between "
                             "two control steps and stays on its chain (m)")
    chain_gap: int = _static(2, "assoc_chain: a cluster not paired with the previous control "
                             "step may continue a chain last seen up to chain_gap steps back "
                             "(gate chain_gate + (g - 1) obstacle_v_max dt for g steps); 1: "
                             "only the previous step")
    chain_break: str = _static(
        "merge_split", "assoc_chain: 'none' (a cluster keeps the chain of its greedy partner), "
        "'merge' (a cluster that is the nearest of two or more clusters of the previous "
        "control step, a merge of obstacles, starts a fresh chain) or 'merge_split' (also "
        "both halves of a split: clusters whose nearest previous cluster is the same)")
    chain_young: str = _static(
        "own", "assoc_chain: a cluster whose chain has no cluster in the comparison scan (a "
        "chain younger than T, or one broken by a split or an occlusion): 'new' (it cannot be "
        "DYNAMIC: no partner on its chain), 'paper' (its partner is chosen as without "
        "chains; the chain rule binds only chains that reach back T) or 'chain' (as 'paper', "
        "but a DYNAMIC outcome takes its velocity from its own chain, over the chain's age, "
        "where the chain is at least T/2 old, and is NEW where it is younger) or 'own' (by "
        "its own chain alone: DYNAMIC once the chain is chain_min_age old and its centre has "
        "moved theta_delta or more since the chain's oldest cluster less than T back, at no "
        "more than obstacle_v_max, with the chain's velocity; else NEW, or STATIC where "
        "Fig. 4 says so)")
    chain_override: bool = _static(
        True, "chain_young 'own': a cluster whose chain reaches back T and that Fig. 4 (or a "
        "partner rule) does not call DYNAMIC is judged by its own chain too, on the same "
        "conditions, where chain_override_by shows it moved (default measured: "
        "docs/perception.md, Session 21)")
    chain_override_by: str = _static(
        "intrusion", "chain_override: what shows that a chain moved: 'place' (the scan shows it "
        "gone from the chain's old place and it does not slide along itself) or 'intrusion' "
        "(its points stand where the scan T/4 back saw free space, classification.intrusion; "
        "the ring buffer keeps each scan's ranges)")
    slide_thick_m: float = _num(0.03, "chain_override: a cluster whose points spread less than "
                                "this across their principal axis is a straight run (m)")
    slide_cos: float = _num(0.7, "chain_override: a straight run displaced within acos of "
                            "this of its axis slides along itself (a wall's visible part)")
    chain_min_age: float = _num(0.5, "assoc_chain, chain_young 'own': the youngest chain (s) "
                                "whose own motion may call it DYNAMIC")
    chain_max_radius: float = _num(0.6, "chain_young 'own': the largest cluster (its radius, "
                                   "m) judged by its own chain (larger: structure)")
    chain_min_points: int = _num(3, "chain_young 'own': the fewest points of a cluster judged "
                                 "by its own chain (chain_break: that counts in a merge or "
                                 "a split)")
    chain_view_ratio: float = _num(1.5, "chain_young 'own': the chain's velocity is taken from "
                                   "its oldest view with at least 1 / chain_view_ratio of the "
                                   "current cluster's points")
    chain_edge_m: float = _num(0.3, "chain_young 'own': a cluster with a point within this of "
                               "the window radius (the sensor's reach) is not judged by its "
                               "own chain (its visible part slides as the robot moves)")
    tracker: str = _static("none", "velocity of dynamic clusters: 'none' (Eqs. 13-15) or "
                           "'kalman' (a constant-velocity Kalman filter per track, atcm_jax."
                           "tracker; Eq. 13 until a track has track_min_updates updates)")
    max_tracks: int = _static(8, "track slots of the Kalman tracker")
    track_gate: float = _num(0.5, "a cluster farther than this from a track's predicted "
                             "position is not its measurement (m)")
    track_q: float = _num(0.5, "white-acceleration noise of the constant-velocity model "
                          "(m/s^2 per sqrt(Hz))")
    track_r: float = _num(0.1, "measurement noise of a cluster centre (m)")
    track_v0_std: float = _num(0.5, "velocity uncertainty of a new track (m/s)")
    track_max_misses: int = _num(5, "a track not updated for more steps than this dies")
    track_min_updates: int = _num(3, "updates before a track's velocity replaces Eq. 13's")

    def __post_init__(self):
        _validate(self)

    @classmethod
    def paper(cls, **changes: Any) -> "Params":
        """The preset with only the paper's own rules: every rule added beyond it off
        (`PAPER_RULES`: the livelock rules, and the paper's estimator: Eq. 12's arg-max
        association, Eq. 6 centres, Eqs. 13-15 over one interval T, no track check, no
        tracker), everything else as `Params()` (theta0 keeps its default: SPEC §3 allows the
        additive term); `changes` as `replace`."""
        return cls(**PAPER_RULES).replace(**changes)

    # -- conveniences -----------------------------------------------------------------------
    def fallback_fan(self) -> "Params":
        """The parameters of `arc_fallback`'s second fan: curvature up to
        ``fallback_kappa_factor`` / window radius, the window map checked on the first
        ``fallback_check_frac`` of each arc, movers on all of it (the step and the reference
        score it alike)."""
        return self.replace(kappa_max_factor=self.fallback_kappa_factor,
                            arc_check_frac=self.fallback_check_frac, horizon_static_only=True)

    def replace(self, **changes: Any) -> "Params":
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)} - set(COMPAT_FIELDS)
        if unknown:
            raise ValueError(f"Params: unknown field(s) {sorted(unknown)}")
        changes = _compat(changes, changes.get("resolution", self.resolution))
        return dataclasses.replace(self, **changes)

    # -- cell counts derived from lengths (static; see the module doc) ----------------------
    @property
    def range_m(self) -> float:
        """Sensor range rho_max in metres (``sensor_range``, or ``window_radius``)."""
        return float(self.window_radius if self.sensor_range is None else self.sensor_range)

    @property
    def rw(self) -> int:
        """Window radius in cells of the map grid, rounded up (the paper's 8 at 0.5 m)."""
        return cells_for(self.window_radius, self.resolution)

    @property
    def scan_cells(self) -> int:
        """Sensor range in cells of the map grid, rounded up (static)."""
        return cells_for(self.range_m, self.resolution)

    @property
    def ref_rw(self) -> int:
        """Window radius in cells of the reference grid (``ref_cell``), rounded up."""
        return cells_for(self.window_radius, self.ref_cell)

    @property
    def entries_pool(self) -> int:
        """Window-map cells a side of one cell of W's grid (``entries_grid``; static): 1 on
        'map', else `pool_cells` of ``ref_cell`` on the map grid (10 at 0.05 m, 3 at 0.15 m,
        1 at 0.5 m and coarser)."""
        return pool_cells(self.ref_cell, self.resolution) if self.entries_grid == "reference" \
            else 1

    @property
    def clear_cells(self) -> int:
        """Cells each side that the window-map clearance test examines (``clearance_reach``)."""
        return cells_for(self.clearance_reach, self.resolution)

    @property
    def window_params(self) -> "Params":
        """These parameters on the local window map's grid: bound to ``window_cell`` (never
        finer than the map's resolution); self without one. Their derived counts (rw,
        scan_cells, clear_cells, local_map_half) are the window map's."""
        if self.window_cell is None or float(self.window_cell) <= float(self.resolution):
            return self
        return self.for_resolution(float(self.window_cell))

    @property
    def keeps_ranges(self) -> bool:
        """Whether the ring buffer keeps each scan's ranges (the intrusion test reads them:
        ``intrusion``, or ``chain_override`` by 'intrusion')."""
        return bool(self.intrusion) or (bool(self.chain_override)
                                        and self.chain_override_by == "intrusion")

    @property
    def local_map_cells(self) -> int:
        """Side (cells of the map grid) of the local window map (``window_map``): odd, centred
        on the window centre's cell, half a side of `local_map_half` cells."""
        return 2 * self.local_map_half + 1

    @property
    def local_map_half(self) -> int:
        """Half a side of the local window map in cells: everything the step reads or writes
        on the window map lies within ``window_radius / 2 + contact_reach`` (the robot, which
        builds a new window when it is farther than ``window_radius / 2`` from the centre,
        and its move) plus ``max(window_radius, range)`` (arcs, recovery rays and scan
        points) plus ``clearance_reach`` of the window centre; one cell more for the points
        nudged into the cell they hit."""
        ext = (0.5 * self.window_radius + self.contact_reach
               + max(self.window_radius, self.range_m) + self.clearance_reach)
        return cells_for(ext, self.resolution) + 1

    @property
    def patch_cells(self) -> int:
        """Cells each side of the robot's cell that the contact test examines: the smallest
        P with (P - 1/2) r >= contact_reach (2 at the paper's 0.5 m)."""
        return cells_for(self.contact_reach + 0.5 * self.resolution, self.resolution)

    def for_resolution(self, resolution) -> "Params":
        """These parameters bound to a map of `resolution` (m per cell): ``resolution``
        replaced (so the derived cell counts follow), every length in metres unchanged.
        Returns self when it already matches (to float32 rounding)."""
        r = float(resolution)
        if same_resolution(r, self.resolution):
            return self
        return self.replace(resolution=r)

    @property
    def n_arcs(self) -> int:
        return 2 * self.n_arcs_half + 1

    def to_dict(self) -> dict:
        out = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = list(v) if isinstance(v, tuple) else _plain(v)
        return out

    @classmethod
    def from_dict(cls, d: dict, base: "Params | None" = None) -> "Params":
        if not isinstance(d, dict):
            raise ValueError("Params: expected a JSON object of Params fields")
        names = {f.name for f in dataclasses.fields(cls)} | set(COMPAT_FIELDS)
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"Params: unknown field(s) {unknown}")
        d = dict(d)
        if "rw" in d or "range_cells" in d:
            # an old file: lengths counted in cells of its own resolution
            res = d.get("resolution", (base or cls()).resolution)
            td = d.get("theta_delta")
            if isinstance(td, (int, float)) and not isinstance(td, bool) \
                    and isinstance(res, (int, float)) and not isinstance(res, bool):
                d["theta_delta"] = td * res
        if isinstance(d.get("grid_shape"), list):   # JSON has no tuples; anything else is
            d["grid_shape"] = tuple(d["grid_shape"])  # left to validation (tuple(5) raised)
        return (base or cls()).replace(**d)

    @classmethod
    def load(cls, path) -> "Params":
        try:
            with open(path) as fh:
                d = json.load(fh)
        except OSError as e:
            raise ValueError(f"params file {path}: {e.strerror}") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"params file {path}: not valid JSON ({e.msg})") from None
        except UnicodeDecodeError:
            raise ValueError(f"params file {path}: not valid JSON (not UTF-8 text)") from None
        if isinstance(d, dict) and "tuned_weights" in d:
            _check_tuned_weights(d, path)  # `atcm-jax tune` output
        if isinstance(d, dict) and isinstance(d.get("params"), dict):
            d = d["params"]  # tune's output wraps the fields
        return cls.from_dict(d)


#: accepted by the constructor, `replace` and `from_dict` for old code and files: lengths in
#: cells of the map at ``resolution`` (rw -> window_radius, range_cells -> sensor_range)
COMPAT_FIELDS = ("rw", "range_cells")


def cells_for(length: float, cell: float) -> int:
    """Cells of size `cell` that cover `length` (both metres): ceil, at least 1, tolerant of
    the float32 rounding of a map's resolution (4 m at 0.05 m is 80 cells, not 81)."""
    x = float(length) / float(cell)
    return max(1, math.ceil(x - 1e-6 * max(1.0, x)))


def pool_cells(length: float, cell: float) -> int:
    """Whole cells of size `cell` nearest to `length` (both metres; halves round up), at
    least 1: the side, in cells, of a block of about `length` (float32 resolutions are
    tolerated: 0.5 m on 0.05 m cells is 10)."""
    return max(1, math.floor(float(length) / float(cell) + 0.5 + 1e-6))


def same_resolution(a, b) -> bool:
    """Two resolutions equal up to float32 rounding (a world stores its r as float32)."""
    a, b = float(a), float(b)
    return abs(a - b) <= 1e-6 * max(abs(a), abs(b))


def _compat(kw: dict, resolution) -> dict:
    """Turn the old cell-count keywords into metres (at `resolution`)."""
    if not any(k in kw for k in COMPAT_FIELDS):
        return kw
    kw = dict(kw)
    for old, new, none_ok in (("rw", "window_radius", False),
                              ("range_cells", "sensor_range", True)):
        if old not in kw:
            continue
        v = kw.pop(old)
        if v is None and none_ok:
            kw[new] = None
            continue
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"Params.{old}: must be an integer >= 1 (cells; prefer "
                             f"{new} in metres) (got {v!r})")
        if isinstance(resolution, bool) or not isinstance(resolution, (int, float)) \
                or not resolution > 0:
            raise ValueError(f"Params.resolution: must be positive to convert {old} "
                             f"(got {resolution!r})")
        kw[new] = float(v) * float(resolution)
    return kw


_dataclass_init = Params.__init__


def _init(self, *args, **kw):
    kw = _compat(kw, kw.get("resolution", 0.5))
    _dataclass_init(self, *args, **kw)


_init.__doc__ = _dataclass_init.__doc__
Params.__init__ = _init

#: the fields that `Params.paper()` sets: the paper's rule for every option added beyond it
PAPER_RULES = dict(subtarget="euclid", kappa_max_factor=2.0, arc_check_frac=1.0,
                   arc_check_m=0.0, horizon_static_only=False, safety_feedback=False,
                   safety_hard_m=0.0, turn_commit_deg=0.0, progress_s=0.0, motion_gate=0.0, smooth_motion=False,
                   association="argmax", center_fit="polar", tracker="none",
                   reject_static_partner=False, assoc_predict=False, wait_safe=False,
                   reject_present_partner=False, track_halfway=False, evade=False,
                   blocked_escape=False, early_speed=0.0, evade_hold_s=0.0, escape_hold_s=0.0,
                   assoc_chain=False, arc_fallback=False, intrusion=False,
                   evade_reverse=False, chain_override=False, unmap_movers=False)

TUNED_WEIGHTS = ("eps1", "eps2", "eps3", "eps4")


def _check_tuned_weights(d: dict, path) -> None:
    """A tuned-weights file (``{"params": {...}, "tuned_weights": {"eps1": .., ...}, ...}``, as
    `atcm-jax tune` writes) must carry all four Eq. 16 weights, finite and > 0, and agree with
    the eps fields of its "params" (which are the ones used)."""
    tw = d["tuned_weights"]
    where = f"params file {path}: tuned_weights"
    if not isinstance(tw, dict):
        raise ValueError(f"{where}: must be an object of {', '.join(TUNED_WEIGHTS)}")
    missing = [k for k in TUNED_WEIGHTS if k not in tw]
    if missing:
        raise ValueError(f"{where}: missing {', '.join(missing)}")
    inner = d.get("params") if isinstance(d.get("params"), dict) else {}
    for k in TUNED_WEIGHTS:
        v = tw[k]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f"{where}.{k}: must be a number (got {v!r})")
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{where}.{k}: must be finite and > 0 (got {v!r})")
        p = inner.get(k)
        if isinstance(p, (int, float)) and not isinstance(p, bool) \
                and not math.isclose(p, v, rel_tol=1e-9, abs_tol=0.0):
            raise ValueError(f"{where}.{k}: {v!r} disagrees with params.{k} = {p!r}")


STATIC_FIELDS = tuple(f.name for f in dataclasses.fields(Params) if f.metadata["static"])
NUMERIC_FIELDS = tuple(f.name for f in dataclasses.fields(Params) if not f.metadata["static"])


def _plain(v):
    if isinstance(v, (np.generic,)):
        return v.item()
    return v


def _flatten(p: Params):
    return [getattr(p, n) for n in NUMERIC_FIELDS], tuple(getattr(p, n) for n in STATIC_FIELDS)


def _unflatten(aux, leaves):
    # Bypass __init__: leaves may be tracers or placeholders, never validated.
    obj = object.__new__(Params)
    for n, v in zip(STATIC_FIELDS, aux):
        object.__setattr__(obj, n, v)
    for n, v in zip(NUMERIC_FIELDS, leaves):
        object.__setattr__(obj, n, v)
    return obj


jax.tree_util.register_pytree_node(Params, _flatten, _unflatten)


# ---------------------------------------------------------------------------- validation ----
def _concrete(v):
    """A plain number (None for tracers / arrays we cannot inspect)."""
    if isinstance(v, (bool, int, float, np.integer, np.floating)):
        return float(v)
    if isinstance(v, np.ndarray) and v.shape == ():
        return float(v)
    if isinstance(v, jax.Array) and not isinstance(v, jax.core.Tracer) and v.shape == ():
        return float(v)
    return None


_F32_MAX = float(np.finfo(np.float32).max)
_I32_MAX = 2 ** 31 - 1


def _validate(p: Params) -> None:
    def err(name, why):
        raise ValueError(f"Params.{name}: {why} (got {getattr(p, name)!r})")

    for name, lo in (("n_beams", 2), ("max_clusters", 1), ("max_dynamic", 1),
                     ("n_arcs_half", 1), ("arc_samples", 2), ("boundary_samples", 4),
                     ("history_len", 1), ("max_tracks", 1), ("memory_sweeps", 1), ("evade_steps", 1), ("escape_steps", 1),
                     ("evade_directions", 1), ("ghost_slots", 0), ("chain_gap", 1)):
        v = getattr(p, name)
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
            err(name, "must be an integer")
        if v < lo:
            err(name, f"must be >= {lo}")
    def length(name, none_ok=False):
        v = getattr(p, name)
        if v is None and none_ok:
            return
        if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
            err(name, "must be a number (metres)" + (" or None" if none_ok else ""))
        if not (math.isfinite(v) and v > 0):
            err(name, "must be positive and finite")
    for name in ("resolution", "window_radius", "ref_cell", "clearance_reach", "contact_reach"):
        length(name)
    length("sensor_range", none_ok=True)
    length("window_cell", none_ok=True)
    length("memory_cell")
    for name, cell in (("window_radius", p.resolution), ("window_radius", p.ref_cell),
                       ("sensor_range", p.resolution), ("clearance_reach", p.resolution),
                       ("contact_reach", p.resolution)):
        v = getattr(p, name)
        if v is not None and float(v) / float(cell) > 4096:
            err(name, f"is more than 4096 cells of {cell} m")
    gs = p.grid_shape
    if (not isinstance(gs, tuple) or len(gs) != 2
            or not all(isinstance(g, (int, np.integer)) and not isinstance(g, bool) and g >= 2
                       for g in gs)):
        err("grid_shape", "must be a pair of integers >= 2")
    # the static options' choices; the message lists them as 'a', 'b' or 'c'
    for name, choices in (
            ("arc_axis", ("heading", "obstacle")),
            ("entries_grid", ("map", "reference")),
            ("association", ("argmax", "gated", "gated_one_to_one")),
            ("center_fit", ("polar", "circle")),
            ("window_map", ("auto", "full", "local")),
            ("subtarget", ("euclid", "wavefront", "memory")),
            ("ghost_view", ("drop", "near")),
            ("ghost_from", ("movers", "dynamic", "movers_busy")),
            ("evade_guard", ("soft", "hard")),
            ("evade_plan", ("held", "steered")),
            ("evade_rank", ("goal", "turn")),
            ("fallback_rule", ("blocked", "cheaper", "cheaper_calm")),
            ("chain_young", ("new", "paper", "chain", "own")),
            ("chain_break", ("none", "merge", "merge_split")),
            ("chain_override_by", ("place", "intrusion")),
            ("tracker", ("none", "kalman")),
    ):
        if getattr(p, name) not in choices:
            listed = [repr(c) for c in choices]
            err(name, "must be " + ", ".join(listed[:-1]) + " or " + listed[-1])
    for name in ("clearing", "smooth_motion", "safety_feedback", "reject_static_partner",
                 "assoc_predict", "assoc_decisive", "wait_safe", "reject_present_partner",
                 "track_halfway", "evade", "blocked_escape", "assoc_chain", "chain_override",
                 "intrusion", "evade_reverse", "ghost_dedupe"):
        if not isinstance(getattr(p, name), (bool, np.bool_)):
            err(name, "must be a boolean")
    if not isinstance(p.scan_tables, (bool, np.bool_)):
        err("scan_tables", "must be a boolean")

    vals = {n: _concrete(getattr(p, n)) for n in NUMERIC_FIELDS}
    for n in NUMERIC_FIELDS:
        raw = getattr(p, n)
        if vals[n] is None and not isinstance(raw, jax.Array):
            if isinstance(raw, (str, bytes, list, tuple, dict)) or raw is None:
                err(n, "must be a number")
        if vals[n] is not None and math.isnan(vals[n]):
            err(n, "must not be NaN")
        # the step runs in float32 / int32: a value finite here but beyond float32 would turn
        # into inf there (e.g. inf_penalty = 1e39), a Python int beyond int32 made jit raise
        # an OverflowError (max_steps = 10**12)
        if vals[n] is not None and math.isfinite(vals[n]) and abs(vals[n]) > _F32_MAX:
            err(n, "must be within the float32 range (|value| <= 3.4e38)")

    def check(name, ok, why):
        v = vals[name]
        if v is not None and not ok(v):
            err(name, why)

    pos = lambda v: v > 0 and math.isfinite(v)  # noqa: E731
    nonneg = lambda v: v >= 0 and math.isfinite(v)  # noqa: E731
    finite = math.isfinite
    for n in ("beam_step_deg", "lam", "T", "robot_radius", "v_max", "omega_max",
              "dt", "goal_tol", "horizon", "kappa_max_factor", "fallback_kappa_factor", "tau", "obstacle_v_max",
              "fit_radius_max", "track_gate", "track_r", "track_v0_std", "present_radius",
              "chain_gate"):
        check(n, pos, "must be positive and finite")
    for n in ("noise_std", "theta0", "margin", "gamma_delta", "gamma_eta", "theta_delta",
              "motion_gate", "eps1", "eps2", "eps3", "eps4", "assoc_slack", "track_q",
              "escape_new_speed", "escape_early_speed", "chain_min_age", "chain_max_radius",
              "chain_edge_m"):
        check(n, nonneg, "must be >= 0 and finite")
    check("chain_view_ratio", lambda v: v >= 1 and math.isfinite(v), "must be >= 1 and finite")
    check("slide_thick_m", nonneg, "must be >= 0 and finite")
    check("slide_cos", lambda v: 0 <= v <= 1, "must be in [0, 1]")
    check("fov_start_deg", finite, "must be finite")
    check("spawn_hold", finite, "must be finite (negative: off)")
    check("dropout", lambda v: 0 <= v < 1, "must be in [0, 1)")
    check("arc_check_frac", lambda v: 0 < v <= 1, "must be in (0, 1]")
    check("fallback_check_frac", lambda v: 0 < v <= 1, "must be in (0, 1]")
    check("arc_check_m", nonneg, "must be >= 0 and finite (0: off)")
    check("safety_hard_m", nonneg, "must be >= 0 and finite (0: off)")
    check("turn_commit_deg", lambda v: 0 <= v <= 720, "must be in [0, 720]")
    check("turn_commit_m", pos, "must be positive and finite")
    check("turn_commit_creep", lambda v: 0 <= v <= 1, "must be in [0, 1]")
    check("progress_s", nonneg, "must be >= 0 and finite")
    check("progress_m", nonneg, "must be >= 0 and finite")
    check("memory_wall_cost", nonneg, "must be >= 0 and finite")
    check("memory_clearance", lambda v: 0 <= v <= float(p.memory_cell) + 1e-9,
          "must be in [0, memory_cell]")
    check("recover_s", pos, "must be positive and finite")
    check("theta_s1", lambda v: 0 <= v <= 1, "must be in [0, 1]")
    check("theta_s2", lambda v: 0 <= v <= 1, "must be in [0, 1]")
    check("theta_xi", lambda v: 0 <= v <= 1, "must be in [0, 1]")
    check("head_on_deg", lambda v: 0 <= v < 90, "must be in [0, 90)")
    check("inf_penalty", pos, "must be positive and finite")
    check("min_points", lambda v: v >= 1 and float(v).is_integer(), "must be an integer >= 1")
    check("chain_min_points", lambda v: v >= 1 and float(v).is_integer(), "must be an integer >= 1")
    check("ghost_busy_scans", lambda v: v >= 1 and float(v).is_integer(), "must be an integer >= 1")
    check("intrusion_points", lambda v: v >= 1 and float(v).is_integer() and v <= _I32_MAX,
          "must be an integer >= 1")
    check("intrusion_m", nonneg, "must be >= 0 and finite")
    check("intrusion_range", lambda v: v >= 0, "must be >= 0 (inf: every cluster)")
    check("intrusion_frac", lambda v: 0 <= v <= 1, "must be in [0, 1]")
    check("fit_min_points", lambda v: v >= 3 and float(v).is_integer(),
          "must be an integer >= 3")
    for n in ("track_max_misses", "track_min_updates"):
        check(n, lambda v: v >= 0 and float(v).is_integer() and v <= _I32_MAX,
              "must be an integer >= 0")
    check("max_steps", lambda v: v >= 1 and float(v).is_integer(), "must be an integer >= 1")
    for n in ("min_points", "max_steps"):
        check(n, lambda v: v <= _I32_MAX, f"must be <= {_I32_MAX} (int32)")
    s1, s2 = vals["theta_s1"], vals["theta_s2"]
    if s1 is not None and s2 is not None and not s1 < s2:
        raise ValueError(f"Params.theta_s1: thresholds out of order, need theta_s1 < theta_s2 "
                         f"(got theta_s1={s1}, theta_s2={s2})")
    T, dt = vals["T"], vals["dt"]
    if T is not None and dt is not None and T > 0 and dt > 0:
        lag = T / dt
        if abs(lag - round(lag)) > 1e-6 * max(1.0, lag):
            raise ValueError(f"Params.T: must be a whole multiple of dt (T={T}, dt={dt})")
        if not 1 <= round(lag) <= p.history_len:
            raise ValueError(f"Params.T: T/dt = {round(lag)} must be in 1..history_len "
                             f"({p.history_len}); raise history_len")
    if p.chain_gap > p.history_len:
        err("chain_gap", f"must be <= history_len ({p.history_len})")
    fov, step = vals["fov_start_deg"], vals["beam_step_deg"]
    if fov is not None and step is not None and step * (p.n_beams - 1) > 360 + 1e-9:
        raise ValueError(f"Params.beam_step_deg: {p.n_beams} beams at {step} deg span more "
                         "than 360 deg")
