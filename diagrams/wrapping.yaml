# Tissue wrapping (paper Sec. V-B-2): two dVRK PSMs wrap a thin FEM tissue layer round a
# rigid cylinder (think of a stent graft round a vessel). The tissue lies flat on the base;
# the cylinder lies across its middle (axis along the tissue's width); the arms grasp the
# middles of the two far edges and carry them up and over the tube (rule in
# defgoal_sys/tasks/wrapping.py). Success = coverage: share of 1024 radial rays from the
# middle 70 % of the tube's surface that hit the tissue (defgoal_sys/tasks/coverage.py).
# Context = the cylinder's partial-view cloud. Loaded by defgoal_sys.scenario.load_scenario;
# unknown keys are rejected. Units are in the key names (m, deg, s, Pa, kg/m^3).
time_step_s: 0.005             # larger steps let contact spikes diverge the learned loop (docs/servo.md)
discrete_contact_approximation: sap
gravity_m_s2: [0.0, 0.0, -9.81]
gravity_enabled: true          # false: simulate without gravity (gravity_m_s2 ignored)
cloud_max_points: 2048
robot: psm                     # two PSMs, placed by task.wrapping.arms

task: !WrappingTask
  wrapping:
    cylinder_radius_m: {min: 0.010, max: 0.015}
    tissue_width_m: {min: 0.10, max: 0.20}      # along the axis = the cylinder's length
    tissue_length_m: {min: 0.13, max: 0.15}     # across the axis, far edge to far edge
    tissue_thickness_m: {min: 0.014, max: 0.016}
    yaw_deg: {min: -30.0, max: 30.0}            # the cylinder's axis from world x
    offset_x_m: {min: -0.01, max: 0.01}
    offset_y_m: {min: -0.01, max: 0.01}
    cylinder_clearance_m: 5.0e-4                # tissue top face to the cylinder at rest
    hydroelastic_modulus_pa: 1.0e7              # compliant hydroelastic cylinder (needed for contact)
    hunt_crossley_dissipation_s_m: 5.0
    friction: 0.3
    margin_m: 2.0e-4
    resolution_hint_m: 0.004
    arms:                                       # PSM remote centres of motion (world)
      - name: left                              # holds the far edge on the -y side
        rcm_xyz_m: [0.0, -0.06, 0.19]
        rcm_rpy_deg: [0.0, 0.0, 0.0]
      - name: right                             # holds the +y edge
        rcm_xyz_m: [0.0, 0.06, 0.19]
        rcm_rpy_deg: [0.0, 0.0, 0.0]
    coverage_num_axial: 32                      # 32 x 32 = 1024 rays
    coverage_num_around: 32
    coverage_middle_fraction: 0.7
    success_threshold_percentage: 95.0          # collect keeps demos at or above (the paper's rule)
    step_m: 0.004                               # demonstrator: arc length per control period
    overlap_deg: 40.0                           #   each edge goes this far past the top (20: 18 of 20 demos >= 95 %)
    final_clearance_m: 0.003                    #   edge path radius over the tube (+ thickness for the 2nd arm)
    max_steps: 200

tissue:                        # material and mesh of the layer (sizes come from task.wrapping)
  divisions: [6, 12, 2]        # along the axis, across, through: 6 * nx * ny * nz tetrahedra (864)
  youngs_modulus_pa: 3.0e3     # public material: E 3 kPa, Poisson 0.3, 100 kg/m^3
  poisson_ratio: 0.3
  density_kg_m3: 100.0
  material_model: linear_corotated
  mass_damping_1_s: 0.0
  stiffness_damping_s: 0.01
  drape_clearance_m: 5.0e-4    # bottom face above the base at rest

rigid_contact:                 # the base (compliant hydroelastic); tissue friction
  hydroelastic_modulus_pa: 1.0e6 # softer than the kidney scenes' 1e7 and less friction: with the
  hunt_crossley_dissipation_s_m: 5.0
  friction: 0.2                  #   3 kPa, 1.5 cm layer on the base, 1e7 / 0.5 diverged at dt 0.02
  margin_m: 2.0e-4               #   (tissue corners, 1 of 10 seeds at 864 tets, 5 of 10 at 192)

psm:                           # gains and grasp of both PSMs
  kp: 0.0                      # 0 = the PSM model's per-joint defaults
  kd: 0.0
  grasp_radius_m: 0.008        # the edge vertex and the one below it (a 4 mm point grasp diverged under gravity)

cameras:                        # Drake CameraConfig, fixed in the world
  - name: overhead
    width: 320
    height: 240
    focal: !FovDegrees {y: 50.0}
    z_near: 0.05                  # depth range, m
    z_far: 1.5
    clipping_near: 0.025
    clipping_far: 3.0
    X_PB:                         # looks at (0, 0, 0.02) m
      translation: [0.24, 0.0, 0.3]
      rotation: !Rpy {deg: [-139.3987053549955, 0.0, 90.0]}
    renderer_name: vtk
    depth: true
    label: true

demonstrator:
  control_period_s: 0.05
  settle_time_s: 0.5

servo:                         # the learned bimanual loop (other keys: ServoConfig defaults)
  max_step_m: 0.004            # per arm and 0.1 s period; at 0.01 m, 1 of 6 oracle episodes diverged
  keep_out: true               # keep the tool tips out of the tube fitted to the context cloud (off: 1 of 4
                               #   validation episodes diverged, the tool dragging the layer into the tube)
  keep_out_clearance_m: 0.003
  keep_out_axial_band_m: 0.01  # and each within +-1 cm along the tube's axis of its grasp (without it the two
                               #   edges drifted apart along the axis and sheared the layer off the tube's
                               #   ends: 3 of 38 validation episodes diverged, 0 with it; 5 mm: 3, 2 cm: 3)
  keep_out_floor_below_grasp_m: 0.002  # and each no lower than 2 mm under its grasp, the bound of the servo's
                               #   training paths (a tool driven lower drags its edge into the base; at dt 0.02
                               #   5 of 96 validation episodes diverged without it, 3 with it)
  refine: true                 # the compass search on the goal distance after DeformerNet (both arms, probes
  refine_method: compass_search  #   4 mm then 2 mm; control/compass_refinement.py), cut short by the stall rule
  stall_steps: 15              # at dt 0.01: 5.84 mm median on 96 validation seeds, 0 diverged (8 steps: 6.14 mm, 0;
                               #   at dt 0.02 the 15-step search diverged 3 of 38, the 8-step one 0)
  end_pose: true               # once DeformerNet's step is small, each tool heads for the tip a regression reads off
  end_pose_model: wrapping_end_pose.npz  #   the goal cloud (control/end_pose.py), then the compass search
  small_step_m: 0.001          # with end_pose, the compass search's switch only (the stage switches at 6 mm)
