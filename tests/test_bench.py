"""The bench's stage timing runs at the default parameters (it failed for three sessions after
the coarse memory became a default, and `benchmarks/run_all.py` with it)."""
from atcm_jax import Params
from atcm_jax.bench import stage_times


def test_stage_times_run_at_the_defaults():
    r = stage_times(Params(), batch=2, repeats=1)
    stages = {"scan", "clustering", "classification", "window", "prediction", "morphin",
              "evasion", "motion", "metrics"}
    assert stages <= set(r["share"]) and "full_step" in r["seconds"]
    assert all(v > 0 for v in r["seconds"].values())
    assert abs(sum(r["share"].values()) - 1.0) < 1e-9
