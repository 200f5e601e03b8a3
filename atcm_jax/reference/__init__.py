"""Plain, loop-based NumPy transcription of SPEC.md, stage by stage.

Written to be obviously right rather than fast: it is the oracle every JAX stage is tested
against, and the speed baseline of the benchmarks. Inputs are taken as float32 values (as the
JAX side sees them) and computed in float64.
"""
from .scan import scan_ref, beam_angles_ref, beam_to_world_ref, world_to_cell_ref

__all__ = ["scan_ref", "beam_angles_ref", "beam_to_world_ref", "world_to_cell_ref"]
from .perception import (cluster_scan_ref, coincidence_tau_ref, coincidence_ref,  # noqa: E402
                         spatial_correlation_ref, classify_ref, chain_ids_ref, chain_past_ref,
                         robot_motion_ref,
                         cluster_truth_ref, perception_quality_ref)
from .decision import (predict_ref, ttc_ref, morphin_ref, arc_ref, near_occupied_ref,  # noqa: E402
                       segment_entries_ref, update_perceived_ref, sub_target_ref,
                       update_window_ref, crossed_cells_ref, wavefront_ref,
                       wavefront_sub_target_ref, free_cells_ref, goal_seed_ref)
from .motion import (steer_ref, unicycle_ref, static_distance_ref, dynamic_distance_ref,
                     point_box_distance_ref)
from .tracker import tracks_init_ref, track_step_ref  # noqa: E402
