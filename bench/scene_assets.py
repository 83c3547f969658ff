"""Benchmark of the retraction-scene assets: mesh generators, drape query, PSM simulation.

Prints one JSON line per measurement (medians over repeats; ratios against the default
kidney resolution / real time, measured in the same run):

    .venv/bin/python bench/scene_assets.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable

import numpy as np
from pydrake.math import RigidTransform
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.geometry import SceneGraphConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from defgoal_sys.scene.kidney_mesh import (
    DEFAULT_KIDNEY_RESOLUTION,
    KidneyShape,
    _cached_kidney_mesh,
    kidney_top_height,
    make_kidney_mesh,
)
from defgoal_sys.scene.psm import AddPsm
from defgoal_sys.scene.tissue_mesh import make_tissue_layer_mesh


def _median_seconds(function: Callable[[], object], repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def _emit(**record: object) -> None:
    print(json.dumps(record))


def bench_kidney(repeats: int) -> None:
    """Uncached kidney generation time per resolution, relative to the default one."""
    shape = KidneyShape()
    uncached = _cached_kidney_mesh.__wrapped__
    baseline = _median_seconds(lambda: uncached(shape, DEFAULT_KIDNEY_RESOLUTION), repeats)
    for resolution in (6, 8, DEFAULT_KIDNEY_RESOLUTION, 14):
        seconds = _median_seconds(lambda r=resolution: uncached(shape, r), repeats)
        mesh = uncached(shape, resolution)
        _emit(bench="make_kidney_mesh", resolution=resolution, tets=mesh.num_tets,
              surface_triangles=int(mesh.surface_triangles.shape[0]),
              median_ms=round(1e3 * seconds, 3),
              ratio_vs_default=round(seconds / baseline, 3))


def bench_tissue_and_drape(repeats: int) -> None:
    """Tissue mesh generation, flat vs draped over the kidney (drape = query cost)."""
    kidney = make_kidney_mesh(KidneyShape())

    def drape(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return np.nan_to_num(kidney_top_height(kidney, x, y), nan=0.0) + 1e-3

    for divisions in ((10, 8, 2), (20, 16, 2)):
        size = (0.16, 0.10, 0.01)
        flat = _median_seconds(lambda d=divisions: make_tissue_layer_mesh(size, d), repeats)
        draped = _median_seconds(
            lambda d=divisions: make_tissue_layer_mesh(size, d, z_offset_fn=drape), repeats)
        _emit(bench="make_tissue_layer_mesh", divisions=list(divisions),
              tets=6 * int(np.prod(divisions)), flat_median_ms=round(1e3 * flat, 3),
              draped_median_ms=round(1e3 * draped, 3), draped_over_flat=round(draped / flat, 2))


def bench_psm_hold(repeats: int) -> None:
    """Wall seconds per simulated second of a PD-held PSM (SAP, dt 0.01 s)."""
    q_desired = np.array([0.9, -0.6, 0.15, 1.0, 0.8, -0.9, 0.5])

    def run() -> None:
        builder = DiagramBuilder()
        plant, _ = AddMultibodyPlant(
            MultibodyPlantConfig(time_step=0.01, discrete_contact_approximation="sap"),
            SceneGraphConfig(), builder)
        handles = AddPsm(plant, X_W_rcm=RigidTransform([0.0, 0.0, 0.2]))
        plant.Finalize()
        source = builder.AddSystem(ConstantVectorSource(np.concatenate([q_desired,
                                                                        np.zeros(7)])))
        builder.Connect(source.get_output_port(),
                        plant.get_desired_state_input_port(handles.model_instance))
        simulator = Simulator(builder.Build())
        simulator.AdvanceTo(2.0)

    seconds = _median_seconds(run, repeats)
    _emit(bench="psm_pd_hold", sim_s=2.0, median_wall_s=round(seconds, 4),
          wall_s_per_sim_s=round(seconds / 2.0, 4))


def main() -> None:
    """Runs all benchmarks."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    bench_kidney(args.repeats)
    bench_tissue_and_drape(args.repeats)
    bench_psm_hold(args.repeats)


if __name__ == "__main__":
    main()
