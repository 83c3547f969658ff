"""Physics of the FEM tissue layer in the real retraction plant: material, anchor, gravity.

Each check builds the plant with :func:`defgoal_sys.diagram.MakeTaskDiagram` from the
retraction scenario file, on a coarse mesh (``tissue.divisions = [6, 5, 1]``, kidney
resolution 6), scene seed 1, and simulates the untouched layer for 1 s: no grasp (the
sensing-pass diagram, PSM parked below its remote centre and held there) and no kidney or
base contact (``contact: false``), so the anchored layer hangs as a cantilever from its
anchored strip and its free edge sags under its own weight. (In contact the draped layer
rests on the kidney and the base, whose contact alone moves its free edge by about 1.3 mm
with gravity off on this mesh, more than gravity does: no clean measure of the material.)

The scenario file is ``diagrams/retraction.yaml``, or the file named by the environment
variable ``DEFGOAL_SYS_RETRACTION_SCENARIO`` (``scripts/mutation_check.py`` points it at
mutated copies: modulus x100 and /100, gravity off, anchor removed; each must make at
least one test here fail). The sag bounds were measured on this mesh and seed; a changed
material, density, gravity or anchor in the scenario file is meant to fail them.
"""

import dataclasses
import os
from pathlib import Path

import numpy as np
import pytest
from pydrake.multibody.fem import MaterialModel
from pydrake.systems.analysis import Simulator

from defgoal_sys.diagram import AddScriptedDemonstrator, MakeTaskDiagram, hold_plan
from defgoal_sys.episode import tissue_vertices
from defgoal_sys.scenario import DIAGRAMS_DIR, load_scenario, parse_scenario_tree
from defgoal_sys.station import InitializeStation
from defgoal_sys.tasks.retraction import make_retraction_layout, sample_retraction_params

SCENARIO_ENV = "DEFGOAL_SYS_RETRACTION_SCENARIO"
SEED = 1
SIM_TIME_S = 1.0
COARSE_HANGING = {"tissue.divisions": [6, 5, 1], "task.kidney.resolution": 6, "contact": False}
MATERIAL_MODELS = {
    "linear_corotated": MaterialModel.kLinearCorotated,
    "corotated": MaterialModel.kCorotated,
    "neohookean": MaterialModel.kNeoHookean,
    "linear": MaterialModel.kLinear,
}


@dataclasses.dataclass
class LayerRun:
    """One simulated layer: the built task and what its vertices did (metres).

    Attributes:
        task: The built :class:`defgoal_sys.diagram.TaskDiagram`.
        num_anchored: Vertices behind the anchor's wall plane (reference positions).
        num_free: Vertices on the free edge (farthest from the anchor plane).
        anchored_motion_m: Largest coordinate change of an anchored vertex.
        free_edge_sag_m: Mean downward (-z) displacement of the free-edge vertices.
        free_edge_motion_m: Largest displacement norm of a free-edge vertex.
    """

    task: object
    num_anchored: int
    num_free: int
    anchored_motion_m: float
    free_edge_sag_m: float
    free_edge_motion_m: float


def _scenario_path() -> Path:
    path = os.environ.get(SCENARIO_ENV)
    return Path(path) if path else DIAGRAMS_DIR / "retraction.yaml"


@pytest.fixture(scope="module")
def scenario_path() -> Path:
    return _scenario_path()


@pytest.fixture(scope="module")
def file_tissue(scenario_path) -> dict:
    """The ``tissue`` block as written in the scenario file (read without the loader)."""
    return parse_scenario_tree(scenario_path.read_text())["tissue"]


def _simulate(scenario_path: Path, overrides: dict, mesh_dir: Path) -> LayerRun:
    scenario = load_scenario(scenario_path, task="retraction", overrides={**COARSE_HANGING, **overrides})
    params = sample_retraction_params(scenario, seed=SEED)
    # Nothing grasped, the tool parked and held still: the layer under its own weight.
    task = MakeTaskDiagram(scenario, make_retraction_layout(scenario, params), mesh_dir=mesh_dir, grasp_points_W=None,
                           add_policy=lambda builder, station: AddScriptedDemonstrator(
                               builder, station, hold_plan(station),
                               control_period_s=scenario.demonstrator.control_period_s))
    simulator = Simulator(task.diagram)
    context = simulator.get_mutable_context()
    InitializeStation(task.station, context)
    simulator.Initialize()
    simulator.AdvanceTo(SIM_TIME_S)
    reference = task.station.tissue.reference_vertices_W
    motion = tissue_vertices(task, context) - reference
    behind = (reference - task.station.layout.anchor_point_W) @ task.station.layout.anchor_normal_W
    anchored = behind < 0.0
    free = behind >= behind.max() - 1e-6
    return LayerRun(task=task, num_anchored=int(anchored.sum()), num_free=int(free.sum()),
                    anchored_motion_m=float(np.abs(motion[anchored]).max()) if anchored.any() else 0.0,
                    free_edge_sag_m=float(-motion[free, 2].mean()),
                    free_edge_motion_m=float(np.linalg.norm(motion[free], axis=1).max()))


@pytest.fixture(scope="module")
def runs(scenario_path, file_tissue, tmp_path_factory):
    """``runs(name)``: the 1 s simulation of one configuration, run once per module.

    Names: ``hanging`` (the file's scenario), ``weightless`` (gravity ``[0, 0, 0]``),
    ``stiff`` and ``soft`` (the file's Young's modulus x10 and /10).
    """
    modulus = float(file_tissue["youngs_modulus_pa"])
    configurations = {
        "hanging": {},
        "weightless": {"gravity_m_s2": [0.0, 0.0, 0.0]},
        "stiff": {"tissue.youngs_modulus_pa": 10.0 * modulus},
        "soft": {"tissue.youngs_modulus_pa": modulus / 10.0},
    }
    cache: dict[str, LayerRun] = {}

    def run(name: str) -> LayerRun:
        if name not in cache:
            cache[name] = _simulate(scenario_path, configurations[name], tmp_path_factory.mktemp(name))
        return cache[name]

    return run


def test_built_plant_uses_the_scenario_material(runs, file_tissue):
    """The FEM body Drake registered has the file's modulus, Poisson ratio, density, damping and model."""
    task = runs("hanging").task
    body = task.station.plant.deformable_model().GetBody(task.station.tissue.body_id)
    config = body.config()
    assert config.youngs_modulus() == float(file_tissue["youngs_modulus_pa"])
    assert config.poissons_ratio() == float(file_tissue["poisson_ratio"])
    assert config.mass_density() == float(file_tissue["density_kg_m3"])
    assert config.mass_damping_coefficient() == float(file_tissue["mass_damping_1_s"])
    assert config.stiffness_damping_coefficient() == float(file_tissue["stiffness_damping_s"])
    assert config.material_model() == MATERIAL_MODELS[file_tissue["material_model"]]
    np.testing.assert_array_equal(body.reference_positions().reshape(-1, 3), task.station.tissue.reference_vertices_W)


def test_built_plant_uses_the_scenario_gravity(runs, scenario_path):
    """The plant's gravity field is the file's ``gravity_m_s2``."""
    gravity = parse_scenario_tree(scenario_path.read_text())["gravity_m_s2"]
    np.testing.assert_array_equal(runs("hanging").task.station.plant.gravity_field().gravity_vector(), gravity)


def test_anchored_strip_holds_while_the_free_edge_sags(runs):
    """Under gravity the anchored strip stays put and the free edge sags by a few millimetres.

    Measured (seed 1, 6 x 5 x 1 mesh, 1 s): anchored strip 14 vertices, motion 0.0 m;
    free edge 14 vertices, mean sag 4.79 mm (seeds 2 and 3: 6.48 and 6.67 mm). Bounds:
    sag in [2.4, 9.6] mm, a factor 2 either way (modulus x10 gives 0.49 mm, /10 36 mm).
    """
    run = runs("hanging")
    divisions = COARSE_HANGING["tissue.divisions"]
    edge_row = (divisions[0] + 1) * (divisions[2] + 1)
    assert run.num_anchored >= edge_row and run.num_free == edge_row
    assert run.anchored_motion_m < 1e-6
    assert 2.4e-3 < run.free_edge_sag_m < 9.6e-3


def test_free_edge_stays_still_without_gravity(runs):
    """With gravity ``[0, 0, 0]`` the free edge moves by under a fifth of the sag with gravity.

    Measured (seed 1, 6 x 5 x 1 mesh, 1 s): free-edge motion 0.0 mm without gravity against
    a 4.79 mm sag with it.
    """
    weightless, hanging = runs("weightless"), runs("hanging")
    assert weightless.anchored_motion_m < 1e-6
    assert weightless.free_edge_motion_m < 0.2 * hanging.free_edge_sag_m


def test_stiffer_layer_sags_less_and_softer_layer_more(runs):
    """Young's modulus x10 and /10 change the sag under the same gravity load.

    Measured (seed 1, 6 x 5 x 1 mesh, 1 s): sag 0.485 mm (x10), 4.79 mm (file), 36.3 mm
    (/10, still swinging: 40.2 mm at 0.25 s, 45.7 mm at 0.5 s). Small deflections are
    linear in the compliance: file / stiff = 9.87, asserted in [7, 13]; soft / stiff = 75,
    asserted above 20.
    """
    stiff, hanging, soft = runs("stiff"), runs("hanging"), runs("soft")
    assert stiff.free_edge_sag_m < hanging.free_edge_sag_m < soft.free_edge_sag_m
    assert 7.0 * stiff.free_edge_sag_m < hanging.free_edge_sag_m < 13.0 * stiff.free_edge_sag_m
    assert soft.free_edge_sag_m > 20.0 * stiff.free_edge_sag_m
