"""Trace of D4 (or another obstacle) in the mixed experiment (issue 17, session 9): per step
the robot pose and the obstacle's clusters (centre, label, points, Eq. 12 partner and its
truth). The printed chain ids ("ch") are rebuilt offline from the previous step only (session
8's rule), not the step's own.

    PYTHONPATH=$PWD python benchmarks/d4_chain_trace.py PARAMS_JSON [FIRST LAST [OBSTACLE]]
    PYTHONPATH=$PWD python benchmarks/d4_chain_trace.py '{"assoc_chain": true, "chain_gap": 1}' 44 64
    PYTHONPATH=$PWD python benchmarks/d4_chain_trace.py '{"fallback_rule": "cheaper"}' 40 80 3

OBSTACLE: the ground-truth id of the traced obstacle (default 4, D4; 3 is D3).
"""
import sys, json, numpy as np, jax
from atcm_jax import Params
from atcm_jax.maps import paper_world
from atcm_jax.scenario import run_episode
over = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
P = Params(**over)
w = paper_world("mixed", P)
final, traj, s = run_episode(w, P, jax.random.PRNGKey(0))
print(s["outcome"], [ (d["obstacle"], d["first_step"], d["frames"], d["speed_mps"], d["heading_deg"]) for d in s["detections"]])
print([ (t["step"], t["scenario"], t["obstacle"], t["action"]) for t in s["threats"]])
n = int(np.sum(traj.active)); K = traj.mask.shape[1]
lag = int(round(P.T / P.dt))
# offline chains
chains = np.zeros((n, K), int); nxt = 1
gate = P.chain_gate
for i in range(n):
    m = traj.mask[i]
    for k in range(K):
        chains[i, k] = 0
    if i > 0:
        pm = traj.mask[i-1]
        d = traj.center[i-1][:, None, :] - traj.center[i][None, :, :]
        d2 = (d**2).sum(-1)
        ok = pm[:, None] & m[None, :] & (d2 <= gate*gate)
        used_r, used_c = set(), set()
        order = np.argsort(np.where(ok, d2, np.inf), axis=None)
        for idx in order:
            r, c = divmod(idx, K)
            if not ok[r, c]: break
            if r in used_r or c in used_c: continue
            used_r.add(r); used_c.add(c); chains[i, c] = chains[i-1, r]
    for k in range(K):
        if m[k] and chains[i, k] == 0:
            chains[i, k] = nxt; nxt += 1
lo, hi = int(sys.argv[2]) if len(sys.argv) > 2 else 0, int(sys.argv[3]) if len(sys.argv) > 3 else n
TID = int(sys.argv[4]) if len(sys.argv) > 4 else 4
for i in range(lo, min(hi, n)):
    ks = [k for k in range(K) if traj.mask[i][k] and traj.truth[i][k] == TID]
    if not ks: continue
    row = []
    for k in ks:
        a = int(traj.assoc[i][k]); j = i - lag
        pt = int(traj.truth[j][a]) if (a >= 0 and j >= 0) else -9
        pc = chains[j][a] if (a >= 0 and j >= 0) else -1
        row.append(f"k{k} c=({traj.center[i][k][0]:.2f},{traj.center[i][k][1]:.2f}) L{int(traj.label[i][k])} n{int(traj.n_points[i][k])} ch{chains[i][k]} a{a}(tr{pt},ch{pc})")
    # neighbours: clusters within 1m of D4 cluster
    nb = []
    for k in range(K):
        if traj.mask[i][k] and k not in ks:
            dd = min(np.hypot(*(traj.center[i][k] - traj.center[i][kk])) for kk in ks)
            if dd < 1.0: nb.append(f"k{k} tr{int(traj.truth[i][k])} ch{chains[i][k]} d{dd:.2f} L{int(traj.label[i][k])}")
    print(i, f"pose=({traj.pose[i][0]:.2f},{traj.pose[i][1]:.2f},{np.degrees(traj.pose[i][2]):.0f}) v={float(traj.v[i]):.2f} act={int(traj.action[i])} ev={bool(traj.evade[i])}", " | ".join(row), " || ", "; ".join(nb))
