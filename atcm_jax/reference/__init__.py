"""Plain, loop-based NumPy transcription of SPEC.md, stage by stage.

Written to be obviously right rather than fast: it is the oracle every JAX stage is tested
against, and the speed baseline of the benchmarks. Inputs are taken as float32 values (as the
JAX side sees them) and computed in float64.
"""
from .scan import scan_ref, beam_angles_ref, beam_to_world_ref, world_to_cell_ref

__all__ = ["scan_ref", "beam_angles_ref", "beam_to_world_ref", "world_to_cell_ref"]
