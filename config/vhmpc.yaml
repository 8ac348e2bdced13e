# Default parameters of vhmpc_ros, shared by the planner and plant nodes and the
# in-process tools (vhmpc plan / sim / bench / bounds / experiments).
# ROS parameter-file format: `/**` applies to every node; nested keys become
# dotted parameter names (vehicle.mass_kg).  Override with
#   ros2 run vhmpc_ros planner --ros-args --params-file my.yaml
# Every key is declared once in vhmpc_ros/core/params.py (type, range or choices, unit,
# description, read-only); test/test_params.py checks this file against those defaults.
# The mission block is the default mission of the in-process tools, not a node parameter.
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
      lookahead_phases: 0          # K; 0 = all remaining phases, a sliding window on long missions
      horizon_mode: variable       # variable | fixed
      fixed_horizon_s: 3.0         # T_p of the fixed-horizon MPC (Case A)
      phase_duration_min_s: 0.02
      phase_duration_max_s: 30.0
      solve_budget_s: 0.03         # wall-time budget of one warm solve, guess to plan; a cold one gets 0.8 cycle (README, Performance)
      plan_max_age_s: 0.5          # a previous plan is reused while younger than this
      delay_tilt_rate_radps: 2.5   # realtime: node tilt bound shrinks by 2 x this x (link delay - 30 ms)
      tracking_feedback: true      # LQR on the deviation from the plan's x*(t)
      capture_speed_mps: 0.5       # final state captured within rho and below this speed
      capture_hold_s: 1.0          # in-process runs keep flying this long after capture
      # Weight of a small convex term (T/2) sum w_i ||tau_i / tau_max||^2 added to the
      # running cost. With gamma = 1e-4 the torques are otherwise nearly singular
      # (chattering arcs) and IPOPT needs 3-10x more iterations (README, Solver).
      torque_regularization: 0.1
      solver_backend: ipopt        # NLP solver of every cycle (docs/performance.md)
      next_target_box_m: 0.0       # 0: the next target exactly; > 0: a box, at most rho/(2 sqrt 3) (docs/performance.md)

planner:
  ros__parameters:
    clock_mode: realtime           # realtime | lockstep (lockstep: also use_sim_time:=true)
    control_rate_hz: 100.0         # cmd_wrench rate between solves (realtime mode)
    odom_timeout_s: 0.3            # older odometry is stale: no setpoint (autopilot failsafe), no plan
    link_delay_max_s: 0.18         # realtime: odometry arriving older (median) stops commanding: link too slow
    latency_compensation: true     # solve from the state predicted over the expected solve time
    latency_window: 20             # recent solves whose median is that expected solve time
    initial_latency_s: 0.05        # expected solve time before any solve was timed
    plan_late_s: 0.05              # a plan handed over later than this after its start is not flown
    command_stall_s: 0.05          # a tick this late: the process is starved, stop commanding (failsafe holds)
    command_resume_s: 1.0          # ...until the ticks have been on time this long
    command_ahead_s: 0.0           # > 0: each tick also sends the predicted setpoints this far ahead (costs solve time)
    path_samples_per_phase: 10     # poses per phase in vhmpc/predicted_path
    max_waypoints: 500             # a longer waypoint list is refused, the flying mission kept
    workspace_radius_m: 1000.0     # a waypoint farther from the odom origin is refused
    max_mission_time_s: 3600.0     # a mission planned (or bound) to take longer is refused
    odom_topic: odom
    waypoints_topic: waypoints
    cmd_topic: cmd_wrench
    path_topic: vhmpc/predicted_path
    target_topic: vhmpc/active_target
    odom_frame: odom               # REP 105 world frame; under a namespace e.g. uav1/odom
    base_frame: base_link          # REP 105 body frame; under a namespace e.g. uav1/base_link
    autostart: true                # false: a lifecycle node, unconfigured until `configure` (docs/ros_interface.md)

plant:
  ros__parameters:
    clock_mode: realtime           # realtime | lockstep (lockstep: plant publishes /clock)
    integration_step_s: 0.005
    odom_rate_hz: 100.0            # odometry rate = setpoint sampling rate (lockstep step 10 ms)
    setpoint_hold_s: 0.05          # a setpoint is held at most this long, then the failsafe flies
    failsafe_release_s: 0.2        # the failsafe releases after this long of an unbroken setpoint stream
    failsafe_tilt_rad: 1.7         # the failsafe takes over past this tilt, whatever the setpoints; back once upright
    failsafe_action: hold          # hold | land, once the failsafe has brought the vehicle to rest
    failsafe_land_speed_mps: 0.5   # land: descent speed
    failsafe_land_altitude_m: 0.0  # land: the ground's altitude in odom
    lockstep_timeout_s: 5.0        # lockstep: wall time without an answer before the failsafe
    lockstep_resend_s: 0.1         # lockstep: resend an unanswered step's odom and clock
    diagnostics_period_s: 0.5      # wall time between plant diagnostics
    initial_position_m: [0.0, 0.0, 0.0]   # at rest here at t = 0 (the thesis starts at the origin)
    initial_yaw_rad: 0.0
    odom_topic: odom
    cmd_topic: cmd_wrench
    target_topic: vhmpc/active_target
    disturbance_topic: plant/disturbance
    odom_frame: odom               # REP 105 world frame of the odometry
    base_frame: base_link          # REP 105 body frame (odometry child, cmd_wrench)
    disturbance:
      bound: 0.0                   # W: ||w(t)||_2 <= W at every instant
      profile: none                # none | constant | random | sinusoid | gust | adversarial
      components: all              # all | translational
      seed: 0
      resample_period_s: 0.5       # random profile
      frequency_hz: 0.5            # sinusoid profile
      phase_rad: 0.0               # sinusoid profile
      rotating: false              # sinusoid profile
      gust_duration_s: 1.0         # gust profile
      mean_gap_s: 2.0              # gust profile
    faults:                        # fault injection, all off by default (times: simulated, from t = 0)
      odom_drop_windows_s: [0.0, 0.0]        # [start, end, start, end, ...]: odometry lost in these windows
      odom_delay_s: 0.0                      # realtime: odometry published this much later, own stamp kept
      odom_noise_std: [0.0, 0.0, 0.0, 0.0]   # Gaussian noise: position m, velocity m/s, angles rad, rates rad/s
      setpoint_drop_windows_s: [0.0, 0.0]    # incoming cmd_wrench lost in these windows
      seed: 0                                # seed of the odometry noise
    mismatch:
      mass_scale: 1.0
      inertia_scale: 1.0
      linear_drag_n_per_mps: 0.0
      angular_drag_nm_per_radps: 0.0
