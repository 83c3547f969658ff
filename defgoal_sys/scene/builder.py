"""Plant-building helpers shared by every task: base, rigid organs, FEM tissue, cameras.

Each ``AddXxx(builder_or_plant, ...)`` adds one thing and returns what it added.
"""

import dataclasses
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    AddCompliantHydroelasticProperties,
    AddContactMaterial,
    Box,
    Cylinder,
    GeometryInstance,
    IllustrationProperties,
    MakeRenderEngineVtk,
    Mesh,
    PerceptionProperties,
    ProximityProperties,
    RenderEngineVtkParams,
    RenderLabel,
    Rgba,
    Role,
    SceneGraph,
)
from pydrake.math import RigidTransform
from pydrake.multibody.plant import CoulombFriction, MultibodyPlant
from pydrake.multibody.tree import DeformableBodyId
from pydrake.multibody.fem import DeformableBodyConfig, MaterialModel
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraConfig, RgbdSensor

from defgoal_sys.scenario import RENDERER_NAME, TissueConfig, camera_intrinsics, camera_pose
from defgoal_sys.systems.cloud_extractor import CameraModel


_MATERIAL_MODELS = {
    "linear_corotated": MaterialModel.kLinearCorotated,
    "corotated": MaterialModel.kCorotated,
    "neohookean": MaterialModel.kNeoHookean,
    "linear": MaterialModel.kLinear,
}


def _perception(label: int, rgba: Rgba) -> PerceptionProperties:
    properties = PerceptionProperties()
    properties.AddProperty("label", "id", RenderLabel(label))
    properties.AddProperty("phong", "diffuse", rgba)
    return properties


def _illustration(rgba: Rgba) -> IllustrationProperties:
    properties = IllustrationProperties()
    properties.AddProperty("phong", "diffuse", rgba)
    return properties


def compliant_properties(*, hydroelastic_modulus_pa: float, dissipation_s_m: float,
                         friction: float, margin_m: float = 0.0,
                         resolution_hint_m: float = 0.01) -> ProximityProperties:
    """Compliant-hydroelastic proximity properties for a rigid geometry.

    Deformable-vs-rigid contact needs them; without them the tissue sinks silently.

    Args:
        hydroelastic_modulus_pa: Hydroelastic modulus (Pa).
        dissipation_s_m: Hunt-Crossley dissipation (s/m).
        friction: Static = dynamic Coulomb friction coefficient.
        margin_m: Hydroelastic margin (m).
        resolution_hint_m: Mesh resolution hint for primitives (m).

    Returns:
        The properties.
    """
    properties = ProximityProperties()
    AddCompliantHydroelasticProperties(resolution_hint_m, hydroelastic_modulus_pa, properties)
    AddContactMaterial(dissipation_s_m, None, CoulombFriction(friction, friction), properties)
    if margin_m > 0:
        properties.AddProperty("hydroelastic", "margin", margin_m)
    return properties


def RegisterVisual(plant: MultibodyPlant, body, X_BG: RigidTransform, shape, name: str,
                   rgba: Rgba, label: int):
    """Registers a visual geometry with illustration and a perception render label.

    Args:
        plant: The plant (not finalized).
        body: The rigid body (e.g. ``plant.world_body()``).
        X_BG: Pose of the geometry in the body frame.
        shape: The shape.
        name: Unique geometry name.
        rgba: Colour.
        label: Render label for label images.

    Returns:
        The GeometryId.
    """
    instance = GeometryInstance(X_BG, shape, name)
    instance.set_illustration_properties(_illustration(rgba))
    instance.set_perception_properties(_perception(label, rgba))
    return plant.RegisterVisualGeometry(body, instance)


def AddBase(plant: MultibodyPlant, *, size_m: tuple[float, float, float], label: int,
            properties: ProximityProperties | None) -> None:
    """Adds the base surface (a box whose top face is the world plane z = 0).

    Args:
        plant: The plant (not finalized).
        size_m: Box size (x, y, z) in metres.
        label: Render label.
        properties: Proximity properties (compliant hydroelastic for tissue contact);
            ``None`` registers no collision geometry.
    """
    X_WB = RigidTransform([0.0, 0.0, -0.5 * size_m[2]])
    shape = Box(*size_m)
    world = plant.world_body()
    if properties is not None:
        plant.RegisterCollisionGeometry(world, X_WB, shape, "base_collision", properties)
    RegisterVisual(plant, world, X_WB, shape, "base_visual", Rgba(0.55, 0.35, 0.30, 1.0), label)


def AddRigidMeshOrgan(plant: MultibodyPlant, *, name: str, X_WO: RigidTransform,
                      contact_mesh_path: Path, display_mesh_path: Path,
                      properties: ProximityProperties | None, rgba: Rgba, label: int) -> None:
    """Welds a rigid organ to the world: a tetrahedral mesh for contact, a surface for display.

    Args:
        plant: The plant (not finalized).
        name: Geometry name prefix.
        X_WO: Pose of the organ frame in world.
        contact_mesh_path: Tetrahedral ``.vtk`` (compliant hydroelastic needs a volume mesh;
            a surface OBJ would be replaced by its convex hull, filling concavities).
        display_mesh_path: Surface ``.obj`` for illustration and perception.
        properties: Compliant proximity properties; ``None`` registers no collision geometry.
        rgba: Display colour.
        label: Render label.
    """
    world = plant.world_body()
    if properties is not None:
        plant.RegisterCollisionGeometry(world, X_WO, Mesh(str(contact_mesh_path)), f"{name}_collision", properties)
    RegisterVisual(plant, world, X_WO, Mesh(str(display_mesh_path)), f"{name}_visual", rgba, label)


def AddRigidCylinder(plant: MultibodyPlant, *, name: str, X_WC: RigidTransform, radius_m: float,
                     length_m: float, properties: ProximityProperties | None, rgba: Rgba, label: int) -> Cylinder:
    """Welds a rigid cylinder (axis along its frame's z) to the world.

    Args:
        plant: The plant (not finalized).
        name: Geometry name prefix.
        X_WC: Pose of the cylinder's centre frame in world (axis along ``z_C``).
        radius_m: Radius, metres.
        length_m: Length, metres.
        properties: Compliant-hydroelastic proximity properties (tissue contact needs
            them, :func:`compliant_properties`); ``None`` registers no collision geometry.
        rgba: Display colour.
        label: Render label.

    Returns:
        The added shape.
    """
    shape = Cylinder(radius_m, length_m)
    world = plant.world_body()
    if properties is not None:
        plant.RegisterCollisionGeometry(world, X_WC, shape, f"{name}_collision", properties)
    RegisterVisual(plant, world, X_WC, shape, f"{name}_visual", rgba, label)
    return shape


def RelabelModelPerception(plant: MultibodyPlant, scene_graph: SceneGraph, model_instance,
                           label: int) -> None:
    """Gives every visual geometry of a parsed model one render label.

    Args:
        plant: The plant (before or after Finalize).
        scene_graph: Its scene graph.
        model_instance: The model instance (e.g. the PSM).
        label: The render label to assign.
    """
    inspector = scene_graph.model_inspector()
    source_id = plant.get_source_id()
    for body_index in plant.GetBodyIndices(model_instance):
        body = plant.get_body(body_index)
        for geometry_id in plant.GetVisualGeometriesForBody(body):
            old = inspector.GetPerceptionProperties(geometry_id)
            illustration = inspector.GetIllustrationProperties(geometry_id)
            rgba = Rgba(0.6, 0.6, 0.65, 1.0)
            if illustration is not None and illustration.HasProperty("phong", "diffuse"):
                rgba = illustration.GetProperty("phong", "diffuse")
            if old is not None:
                scene_graph.RemoveRole(source_id, geometry_id, Role.kPerception)
            scene_graph.AssignRole(source_id, geometry_id, _perception(label, rgba))


@dataclasses.dataclass(frozen=True)
class TissueHandles:
    """What :func:`AddTissue` added.

    Attributes:
        body_id: The deformable body id.
        geometry_id: Its geometry id (key into the plant's deformable configuration port).
        reference_vertices_W: (V, 3) reference vertex positions in world, metres.
        num_tetrahedra: Tetrahedron count.
    """

    body_id: DeformableBodyId
    geometry_id: object
    reference_vertices_W: np.ndarray
    num_tetrahedra: int


def deformable_config(tissue: TissueConfig) -> DeformableBodyConfig:
    """The FEM material of a tissue configuration.

    Args:
        tissue: Scenario tissue block.

    Returns:
        Drake's body config (Young's modulus, Poisson ratio, density, damping, model).
    """
    config = DeformableBodyConfig()
    config.set_youngs_modulus(tissue.youngs_modulus_pa)
    config.set_poissons_ratio(tissue.poisson_ratio)
    config.set_mass_density(tissue.density_kg_m3)
    config.set_mass_damping_coefficient(tissue.mass_damping_1_s)
    config.set_stiffness_damping_coefficient(tissue.stiffness_damping_s)
    config.set_material_model(_MATERIAL_MODELS[tissue.material_model])
    return config


def AddTissue(plant: MultibodyPlant, *, name: str, mesh_path: Path, vertices_W: np.ndarray,
              num_tetrahedra: int, tissue: TissueConfig, label: int, rgba: Rgba,
              friction: float = 0.5) -> TissueHandles:
    """Registers an FEM tissue body whose VTK vertices are already in world coordinates.

    Args:
        plant: The plant (not finalized; discrete SAP).
        name: Body name.
        mesh_path: Tetrahedral ``.vtk`` file (vertices in world frame).
        vertices_W: (V, 3) the same vertices, for bookkeeping.
        num_tetrahedra: Tetrahedron count.
        tissue: Material block.
        label: Render label.
        rgba: Display colour.
        friction: Coulomb friction coefficient.

    Returns:
        The handles.
    """
    instance = GeometryInstance(RigidTransform(), Mesh(str(mesh_path)), name)
    proximity = ProximityProperties()
    AddContactMaterial(None, None, CoulombFriction(friction, friction), proximity)
    instance.set_proximity_properties(proximity)
    instance.set_illustration_properties(_illustration(rgba))
    instance.set_perception_properties(_perception(label, rgba))
    model = plant.mutable_deformable_model()
    body_id = model.RegisterDeformableBody(instance, deformable_config(tissue), 1.0)
    return TissueHandles(body_id=body_id, geometry_id=model.GetGeometryId(body_id),
                         reference_vertices_W=np.asarray(vertices_W, float).copy(),
                         num_tetrahedra=int(num_tetrahedra))


def camera_model(camera: CameraConfig) -> CameraModel:
    """Intrinsics and world pose of a scenario camera.

    Args:
        camera: A validated scenario camera (Drake ``CameraConfig``).

    Returns:
        The model used by the renderer and the cloud extractor.
    """
    return CameraModel(name=camera.name, info=camera_intrinsics(camera), X_WC=camera_pose(camera))


def _load_triton_before_mesa() -> None:
    """Loads torch's compiler stack (and Triton's bundled LLVM) before the renderer.

    The headless VTK renderer brings Mesa's llvmpipe, which loads the system LLVM. If
    Triton's own LLVM is loaded after it, the process segfaults; torch imports Triton
    lazily (e.g. the first time an optimizer is built), so a process that renders and
    later trains would crash. Loading it first avoids the clash (measured: render then
    ``import triton`` segfaults; the reverse order works).
    """
    import torch._dynamo  # noqa: F401  (imported for its side effect)


def AddRenderer(scene_graph: SceneGraph) -> str:
    """Adds the headless VTK render engine (EGL) once.

    Args:
        scene_graph: The scene graph.

    Returns:
        The renderer name.
    """
    if not scene_graph.HasRenderer(RENDERER_NAME):
        _load_triton_before_mesa()
        scene_graph.AddRenderer(RENDERER_NAME, MakeRenderEngineVtk(RenderEngineVtkParams()))
    return RENDERER_NAME


def AddCamera(builder: DiagramBuilder, scene_graph: SceneGraph, camera: CameraConfig) -> tuple[RgbdSensor, CameraModel]:
    """Adds a world-fixed RgbdSensor rendering colour, depth and labels.

    Args:
        builder: The diagram builder.
        scene_graph: The scene graph (its query port feeds the sensor).
        camera: A validated scenario camera (Drake ``CameraConfig``: intrinsics, clipping,
            depth range ``z_near``..``z_far`` and pose ``X_PB`` in the world).

    Returns:
        ``(sensor, camera_model)``.
    """
    AddRenderer(scene_graph)
    model = camera_model(camera)
    color_camera, depth_camera = camera.MakeCameras()
    sensor = builder.AddNamedSystem(
        f"camera_{camera.name}",
        RgbdSensor(parent_id=scene_graph.world_frame_id(), X_PB=model.X_WC,
                   color_camera=color_camera, depth_camera=depth_camera))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    return sensor, model
