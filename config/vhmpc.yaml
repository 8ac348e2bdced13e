# Default parameters of vhmpc_ros, shared by the planner and plant nodes and the
# in-process tools (vhmpc plan / sim / bench / bounds / experiments).
# ROS parameter-file format: `/**` applies to every node; nested keys become
# dotted parameter names (vehicle.mass_kg).  Override with
#   ros2 run vhmpc_ros planner --ros-args --params-file my.yaml
/**:
  ros__parameters:
    vehicle:
      mass_kg: 0.468               # m
      inertia_xx_kgm2: 4.856e-3    # Ixx
      inertia_yy_kgm2: 4.856e-3    # Iyy
      inertia_zz_kgm2: 8.801e-3    # Izz
      gravity_mps2: 9.81           # g, acting along world -z (ENU)
    limits:
      thrust_max_n: 11.47716       # 2.5 m g
      thrust_min_n: 0.0
      torque_xy_max_nm: 0.3        # |tau_x|, |tau_y|
      torque_z_max_nm: 0.1         # |tau_z|
      tilt_max_rad: 1.2            # |phi|, |theta| (clear of the Euler singularity)
    mission:
      # The thesis mission (Section 3.3): interior waypoints, then the final rest point.
      waypoints_m: [10.0, 10.0, 15.0, 10.0, 10.0, 0.0, 13.0, 18.0, 20.0, 10.0, 10.0, 15.0]
      final_position_m: [10.0, 10.0, 5.0]
      final_yaw_rad: 0.0
    mpc:
      cycle_period_s: 0.1          # delta t
      waypoint_tolerance_m: 0.5    # rho
      gamma: 1.0e-4                # weight on ||u|| in integral(1 + gamma ||u||) dt
      nodes_per_phase: 8           # N: N+1 LGL nodes per phase (README: why 8)
      lookahead_phases: 0          # K; 0 = all remaining phases
      horizon_mode: variable       # variable | fixed
      fixed_horizon_s: 3.0         # T_p of the fixed-horizon MPC (Case A)
      phase_duration_min_s: 0.02
      phase_duration_max_s: 30.0
      solve_budget_s: 0.09         # wall-time budget of one solve (below delta t)
      plan_max_age_s: 0.5          # a previous plan is reused while younger than this
      tracking_feedback: true      # LQR on the deviation from the plan's x*(t)
      capture_speed_mps: 0.5       # final state captured within rho and below this speed
      capture_hold_s: 1.0          # in-process runs keep flying this long after capture
      # Weight of a small convex term (T/2) sum w_i ||tau_i / tau_max||^2 added to the
      # running cost. With gamma = 1e-4 the torques are otherwise nearly singular
      # (chattering arcs) and IPOPT needs 3-10x more iterations (README, Solver).
      torque_regularization: 0.1

planner:
  ros__parameters:
    control_rate_hz: 100.0
    odom_timeout_s: 0.3
    odom_topic: odom
    waypoints_topic: waypoints
    cmd_topic: cmd_wrench
    path_topic: vhmpc/predicted_path

plant:
  ros__parameters:
    integration_step_s: 0.005
    odom_rate_hz: 100.0
    setpoint_timeout_s: 0.5
    disturbance:
      bound: 0.0                   # W: ||w(t)||_2 <= W at every instant
      profile: none                # none | constant | random | sinusoid | gust | adversarial
      components: all              # all | translational
      seed: 0
      resample_period_s: 0.5
    mismatch:
      mass_scale: 1.0
      inertia_scale: 1.0
      linear_drag_n_per_mps: 0.0
      angular_drag_nm_per_radps: 0.0
