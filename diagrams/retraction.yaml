# Surgical retraction (paper Sec. V-B-1): lift a tissue layer off a kidney until every
# tissue point has passed the target plane that bisects the kidney along its long axis.
# Loaded by defgoal_sys.scenario.load_scenario into defgoal_sys.scenario.Scenario;
# unknown keys are rejected. Units are in the key names (m, deg, s, Pa, kg/m^3).
time_step_s: 0.02
discrete_contact_approximation: sap
gravity_m_s2: [0.0, 0.0, -9.81]
cloud_max_points: 2048

task: !RetractionTask
  kidney:                       # adult human kidney ranges
    length_m: {min: 0.10, max: 0.13}
    width_m: {min: 0.05, max: 0.07}
    thickness_m: {min: 0.03, max: 0.04}
    yaw_deg: {min: -40.0, max: 40.0}
    offset_x_m: {min: -0.01, max: 0.01}
    offset_y_m: {min: -0.01, max: 0.01}
    embed_fraction: 0.25        # share of the thickness below the base surface
    resolution: 8

rigid_contact:                # the base and the kidney (compliant hydroelastic); tissue friction
  hydroelastic_modulus_pa: 1.0e7
  hunt_crossley_dissipation_s_m: 5.0
  friction: 0.5
  margin_m: 2.0e-4

tissue:                       # box-like layer, uniform sizes
  length_fraction: {min: 0.55, max: 0.8}    # of the kidney length (its ends stay visible)
  offset_x_fraction: {min: -0.08, max: 0.08} # shift along the kidney, share of its length
  width_m: {min: 0.10, max: 0.12}           # from the anchored edge across the kidney
  thickness_m: {min: 0.006, max: 0.009}
  anchor_gap_m: {min: 0.008, max: 0.015}    # anchored edge to the kidney's side
  yaw_deg: {min: -5.0, max: 5.0}            # relative to the kidney
  divisions: [10, 8, 2]                     # 6 * nx * ny * nz tetrahedra (960)
  youngs_modulus_pa: 3.0e4
  poisson_ratio: 0.3
  density_kg_m3: 100.0
  material_model: linear_corotated
  mass_damping_1_s: 0.0
  stiffness_damping_s: 0.01
  anchor: wall                # zero-displacement boundary condition on the anchored edge; none: free
  anchor_width_m: 0.01
  drape_clearance_m: 5.0e-4
  drape_max_slope: 0.8         # steepest slope of the draped layer (rise over run)

psm:
  rcm_xyz_m: [0.0, 0.0, 0.17]
  rcm_rpy_deg: [0.0, 0.0, 0.0]
  kp: 0.0                     # joint PD gains; 0 = the PSM model's per-joint defaults
  kd: 0.0
  grasp_radius_m: 0.007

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
      translation: [0.0, 0.22, 0.3]
      rotation: !Rpy {deg: [-141.84277341263095, 0.0, -180.0]}
    renderer_name: vtk
    depth: true
    label: true

demonstrator:
  control_period_s: 0.05
  step_m: 0.004
  max_steps: 160
  sweep_deg: 120.0
  radius_scale: 0.92
  settle_time_s: 0.3
  success_threshold_percentage: 99.0
  overshoot_steps: 6          # keep going this many steps after first success

servo:                        # learned closed loop (DeformerNet), replans every period
  control_period_s: 0.1
  max_step_m: 0.01            # bound on the commanded tool-tip translation per period
  small_step_m: 0.0015        # stop when every predicted |translation| component is below
  shape_tolerance_m: 0.002    # stop when the goal mean-NN distance is below
  max_steps: 60
  min_steps: 3
  stall_steps: 30             # stop when the goal distance has not improved by
  stall_tolerance_m: 0.001    #   1 mm in 30 steps (room for the refinement's probes)
  settle_time_s: 0.3
  refine: true                # once DeformerNet's step is within small_step_m and the goal
  refine_method: compass_search  # within 18 mm mean NN, a compass search of the tool position
  refine_switch_distance_m: 0.018  # on the measured goal distance: probes of 4 mm, then 2 mm
  refine_step_m: 0.004        #   (validation seeds 5000-5019, docs/servo.md); the
  refine_min_step_m: 0.002    #   centroid_jacobian method ended further off
  refine_gain: 0.7            # centroid_jacobian only: 70 % of the centroid error per step
