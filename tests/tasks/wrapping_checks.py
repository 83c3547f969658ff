"""Coverage figures the wrapping tests compare an episode's report against, computed here
and not by the code under test: the flat layer's coverage (the scene before anything
moves) and the coverage of a final mesh by the plain-loop reference implementation."""

from __future__ import annotations

import numpy as np

from defgoal_sys.scenario import Scenario
from defgoal_sys.tasks.coverage import coverage_percentage_reference
from defgoal_sys.tasks.wrapping import WrappingLayout, make_wrapping_layout, sample_wrapping_params, wrapping_coverage


def flat_coverage(scenario: Scenario, seed: int) -> float:
    """Coverage (%) of seed ``seed``'s layer as laid out, under the tube (measured 35-60 %)."""
    layout = make_wrapping_layout(scenario, sample_wrapping_params(scenario, seed))
    return wrapping_coverage(layout.tissue_mesh_W.vertices, layout, scenario)


def reference_coverage(vertices_W: np.ndarray, layout: WrappingLayout, scenario: Scenario) -> float:
    """Coverage (%) of the tissue at ``vertices_W``, one Python loop per ray and triangle."""
    w = scenario.task.wrapping
    return coverage_percentage_reference(
        vertices_W, layout.surface_triangles, X_WC=layout.X_WC, radius_m=layout.cylinder_radius_m,
        length_m=layout.cylinder_length_m, num_axial=w.coverage_num_axial, num_around=w.coverage_num_around,
        middle_fraction=w.coverage_middle_fraction)
