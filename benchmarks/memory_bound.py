"""Is the lockstep step limited by memory bandwidth at large batches? (issue 7)

Three measurements, in the same run:

1. the machine's memory bandwidth: a jitted triad ``a * 1.5 + b`` on 64 MiB float32 arrays
   (far beyond the 2 MiB L2 of a core), median of 20 calls, in one process and in two
   processes at once (both cores);
2. what XLA says the step moves: ``cost_analysis()`` of the compiled, vmapped `step`
   ("bytes accessed": operand and result bytes of every kernel; "flops"), per robot-step;
3. the rollout's throughput at batch 64 ... 4096 on one host device and sharded over two (one
   per core, `bench.bench_step_host_devices`): the gain from the second core.

    python benchmarks/memory_bound.py      # about 4 minutes on 2 cores

writes ``benchmarks/results/memory_bound.json``.
"""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import jax

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import machine_info, write_json        # noqa: E402

from atcm_jax import Params                        # noqa: E402
from atcm_jax.bench import warm_states, bench_step_host_devices, bench_worlds  # noqa: E402

_TRIAD = r"""
import json, time, jax, jax.numpy as jnp, numpy as np
n = 16 * 2 ** 20                                   # 64 MiB per array
a, b = jnp.ones(n, jnp.float32), jnp.ones(n, jnp.float32)
f = jax.jit(lambda a, b: a * 1.5 + b)
f(a, b).block_until_ready()
ts = []
for _ in range(20):
    t = time.perf_counter(); f(a, b).block_until_ready(); ts.append(time.perf_counter() - t)
print(json.dumps({"gb_per_s": 3 * 4 * n / float(np.median(ts)) / 1e9}))
"""


def triad(processes: int) -> list[float]:
    procs = [subprocess.Popen([sys.executable, "-c", _TRIAD], stdout=subprocess.PIPE, text=True)
             for _ in range(processes)]
    return [json.loads(p.communicate()[0].strip().splitlines()[-1])["gb_per_s"] for p in procs]


def step_cost(params, batch: int = 1024) -> dict:
    from atcm_jax.step import step
    worlds, keys = bench_worlds(params, batch)
    st = warm_states(worlds, keys, params)
    c = jax.jit(jax.vmap(step, in_axes=(0, 0, None))).lower(worlds, st, params).compile()
    ca = c.cost_analysis()
    ca = ca[0] if isinstance(ca, (list, tuple)) else ca
    return {"batch": batch, "bytes_per_robot_step": ca["bytes accessed"] / batch,
            "flops_per_robot_step": ca["flops"] / batch}


def main():
    p = Params()
    one, two = triad(1), triad(2)
    res = {"triad_gb_per_s": {"one_process": round(one[0], 2),
                              "two_processes_each": [round(x, 2) for x in two],
                              "two_processes_sum": round(sum(two), 2)}}
    print(json.dumps(res), flush=True)
    res["step_cost"] = step_cost(p)
    print(json.dumps(res["step_cost"]), flush=True)
    rows = []
    for batch, steps in ((64, 200), (256, 100), (1024, 40), (4096, 10)):
        r1 = bench_step_host_devices(batch, steps, 1)["robot_steps_per_s"]
        r2 = bench_step_host_devices(batch, steps, 2)["robot_steps_per_s"]
        rows.append({"batch": batch, "one_device": round(r1), "two_devices": round(r2),
                     "gain": round(r2 / r1, 3)})
        print(json.dumps(rows[-1]), flush=True)
    res["throughput"] = rows
    bw = res["triad_gb_per_s"]["two_processes_sum"]
    need = 50_000 * res["step_cost"]["bytes_per_robot_step"] / 1e9
    res["bandwidth_needed_for_50k_gb_per_s"] = round(need, 1)
    res["robot_steps_per_s_at_triad_bandwidth"] = round(
        bw * 1e9 / res["step_cost"]["bytes_per_robot_step"])
    res["machine"] = machine_info()
    write_json(Path(__file__).resolve().parent / "results" / "memory_bound.json", res)
    print(json.dumps({k: res[k] for k in ("bandwidth_needed_for_50k_gb_per_s",
                                          "robot_steps_per_s_at_triad_bandwidth")}))


if __name__ == "__main__":
    main()
