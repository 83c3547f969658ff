# Hand-conditioned retraction (paper Sec. V-C): a thin flap lies flat on a base, anchored
# along one edge; a human hand rests beyond its free edge. The flap is turned back over
# its anchored edge until it clears the space in front of the hand's fingertips (the
# clearance plane; rule in defgoal_sys/tasks/hand_retraction.py). Context = the hand's
# partial-view cloud. Loaded by defgoal_sys.scenario.load_scenario; unknown keys are
# rejected. Units are in the key names (m, deg, s, Pa, kg/m^3).
time_step_s: 0.02
discrete_contact_approximation: sap
gravity_m_s2: [0.0, 0.0, -9.81]
cloud_max_points: 2048
robot: baxter                 # the paper's physical experiments: Baxter with a laparoscopic tool

task: !HandRetractionTask
  hand_scene:
    tissue_length_m: {min: 0.10, max: 0.13}   # along the anchored edge
    offset_x_m: {min: -0.01, max: 0.01}
    offset_y_m: {min: -0.01, max: 0.01}
    lateral_fraction: {min: -0.35, max: 0.35} # fingertip along the free edge, share of the length
    gap_m: {min: 0.005, max: 0.02}            # fingertip beyond the free edge
    yaw_deg: {min: -25.0, max: 25.0}          # heading relative to pointing at the anchored edge
    curl: {min: 0.0, max: 0.6}                # 0 flat .. 1 fist
    spread: {min: 0.0, max: 1.0}
    thumb_abduction: {min: 0.0, max: 1.0}
    clear_depth_m: 0.05                       # space cleared in front of the fingertips
    anchor_margin_m: 0.012                    # the anchored strip stays this far beyond the plane

tissue:                       # thin flap; the length comes from task.hand_scene.tissue_length_m
  width_m: {min: 0.08, max: 0.10}           # from the anchored edge to the free edge
  thickness_m: {min: 0.004, max: 0.006}
  yaw_deg: {min: -20.0, max: 20.0}          # the flap's heading on the base
  divisions: [10, 8, 2]                     # 960 tetrahedra
  youngs_modulus_pa: 3.0e4
  poisson_ratio: 0.3
  density_kg_m3: 100.0
  material_model: linear_corotated
  mass_damping_1_s: 0.0
  stiffness_damping_s: 0.01
  anchor: wall
  anchor_width_m: 0.01
  drape_clearance_m: 5.0e-4

rigid_contact:                # the base (compliant hydroelastic); tissue friction
  hydroelastic_modulus_pa: 1.0e7
  hunt_crossley_dissipation_s_m: 5.0
  friction: 0.5
  margin_m: 2.0e-4

baxter:
  torso_xyz_m: [-0.8, 0.3, 0.1]
  torso_rpy_deg: [0.0, 0.0, 0.0]
  grasp_radius_m: 0.007
  max_joint_speed_rad_s: 1.0
  tool_down_tolerance_deg: 25.0
  park_xyz_m: [-0.3, 0.0, 0.35]

cameras:                        # Drake CameraConfig, fixed in the world
  - name: overhead              # from the anchored side: the hand never hides the flap
    width: 320
    height: 240
    focal: !FovDegrees {y: 60.0}
    z_near: 0.05                  # depth range, m
    z_far: 1.5
    clipping_near: 0.025
    clipping_far: 3.0
    X_PB:                         # looks at (0, 0.06, 0) m
      translation: [0.0, -0.1, 0.38]
      rotation: !Rpy {deg: [-157.16634582208246, 0.0, 0.0]}
    renderer_name: vtk
    depth: true
    label: true

demonstrator:
  control_period_s: 0.05
  step_m: 0.004
  max_steps: 160
  sweep_deg: 150.0
  radius_scale: 0.92
  settle_time_s: 0.3
  success_threshold_percentage: 99.0
  overshoot_steps: 6

servo:
  control_period_s: 0.1
  max_step_m: 0.01
  small_step_m: 0.006
  shape_tolerance_m: 0.002
  max_steps: 60
  min_steps: 3
  stall_steps: 30             # room for the refinement's probes (8 without it)
  stall_tolerance_m: 0.001
  overshoot_tolerance_m: 0.004 # the servo tends to carry the flap past the goal: stop 4 mm past
  return_to_best: true         #   the best goal distance and go back to that tool pose
  settle_time_s: 0.3
  refine: true                 # compass search of the tool position on the measured goal
  refine_method: compass_search  # distance once DeformerNet's step is within 6 mm and the goal
  refine_switch_distance_m: 0.018  # within 18 mm: probes of 4 mm, then 2 mm (validation
  refine_step_m: 0.004         #   seeds 5000-5011: 2.4 mm against 5.9 mm, docs/servo.md)
  refine_min_step_m: 0.002
