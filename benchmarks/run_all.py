"""Regenerate benchmarks/RESULTS.md and benchmarks/results/bench.json (`atcm-jax bench`).

    python benchmarks/run_all.py [--quick]
"""
import sys
from pathlib import Path

from atcm_jax.cli import main

here = Path(__file__).resolve().parent
args = ["bench", "--out", str(here / "results"), "--markdown", str(here / "RESULTS.md")]
sys.exit(main(args + sys.argv[1:]))
