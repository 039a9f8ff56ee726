# pam_hybrid parameters: the one home of every default.
#
# ROS 2 params-file format. The nodes read it with
#   --ros-args --params-file config/pam_hybrid.yaml
# and the offline tools (pam-hybrid plan/compare) read the same file.
# Nested keys become dotted ROS parameter names (model.mass, ...).
#
# Units: SI, except pressures inside the model, which are in MPa (the unit the
# paper's fitted force curves expect) and carry an `_mpa` suffix. Topics carry
# pressure in Pa; the conversion happens once, in pam_hybrid_msgs_py.
# Source column: Table/eq. of the paper, or [assumed]/[corrected]: docs/model.md,
# "Assumptions and corrections", says what was assumed or corrected and why.

# Model parameters shared by the planner and the plant.
/**:
  ros__parameters:
    model:
      mass: 1.7                    # kg, arm mass (Table II)
      com_length: 0.4              # m, centre-of-mass length (Table II)
      inertia: 0.272               # kg m^2, joint inertia (Table II, = m l^2)
      friction: 0.169              # N m s/rad, viscous joint friction (Table II)
      gravity: 9.81                # m/s^2
      gravity_sign: -1.0           # -1: theta = 0 hangs down and gravity restores it [corrected]
      control_period: 0.004        # s, control and planning period, 250 Hz (Table II)
      pressure_low_mpa: 0.7        # MPa, pressure of the fitted curve f_l (eq. 2)
      pressure_high_mpa: 0.8       # MPa, pressure of the fitted curve f_u (eq. 2)
      force_low_coeffs: [22142.0, -13431.0, 2031.0]   # N, [a_l, b_l, c_l] of f_l(alpha) (Table I)
      force_high_coeffs: [5426.0, -32110.0, 9839.0]   # N, [a_u, b_u, c_u] of f_u(alpha) (Table I)
      tau_fill: 0.08               # s, pressure time constant while filling (eq. 9)
      tau_vent: 0.4                # s, pressure time constant while venting (eq. 9)
      pulley_radius: 0.03          # m [assumed]: not given in the paper
      pam_length: 0.25             # m, PAM natural length [assumed]
      theta_natural: -0.6          # rad, angle at which alpha = 0 [assumed]: lower end of range
      theta_lower: -0.6            # rad, movable range (Fig. 4 caption)
      theta_upper: 1.6             # rad, movable range (Fig. 4 caption)
      stop_margin: 0.05            # rad, the arm's hard stops lie this far outside the movable range [assumed]: the
                                   #   cost's range term is soft (the paper's; the optimal throw dips 9.5 mrad below
                                   #   -0.6 rad); a plan past the stops is planned again inside them (docs/model.md)
      p_ref_max_mpa: 0.8           # MPa, valve command limit [assumed]: rated maximum
      tau_motor_max: 2.0           # N m, |tau_m| limit [assumed]: a light motor, the premise of the hybrid design
      force_model: clamped         # clamped: F = max(0, F_lin) [corrected]; paper_affine: eq. (2) as printed
      force_scale: 1.0             # [-], PAM force = scale * the fitted force (model identification fits it)
      coulomb_friction: 0.0        # N m, Coulomb (static) friction torque of the joint (model identification fits it)
    start:                         # the rest state a throw starts from (x_0), and the plant resets to
      theta: 0.0                   # rad
      theta_dot: 0.0               # rad/s
      pressure_mpa: 0.0            # MPa

pam_planner:
  ros__parameters:
    lock_memory: false             # mlockall: keep every page in RAM, so that no page fault pauses the node (wall-clock timing)
    task:
      mode: pressure               # pressure (proposed, eqs. 24-27) | torque (conventional, eqs. 20-23)
      horizon: 3.0                 # s, T_f (Fig. 4)
      via_time: 2.6                # s, T_th (Fig. 4)
      via_theta: 0.35              # rad, target angle at T_th
      via_theta_dot: 4.0           # rad/s, target velocity at T_th
      final_theta: 0.31            # rad, target angle at T_f
      final_theta_dot: -2.0        # rad/s, target velocity at T_f
      tolerance_theta: 0.01        # rad, a plan that misses a target angle by more is refused
      tolerance_theta_dot: 0.1     # rad/s, likewise for the target velocities
    cost:
      pressure:                    # weights of J_P (Fig. 4 caption)
        w_via_theta: 1.0e+5
        w_via_theta_dot: 1.0e+4
        w_final_theta: 1.0e+5
        w_final_theta_dot: 1.0e+5
        w_pam: 100.0               # on P^2 [MPa^-2 s^-1]
        w_motor: 1.0               # on tau_m^2 [N^-2 m^-2 s^-1]
      torque:                      # weights of J_tau (Fig. 4 caption)
        w_via_theta: 1.0e+5
        w_via_theta_dot: 1.0e+4
        w_final_theta: 1.0e+5
        w_final_theta_dot: 1.0e+5
        w_pam: 10.0                # on tau_p^2 [N^-2 m^-2 s^-1]
        w_motor: 1.0
      w_range: 1.0e+5              # movable-range penalty, per rad^2 s
    solver:                        # box-constrained iLQG and its cold start (docs/model.md, "The dead zone")
      smoothing_force: 1.0         # N, eps_F: softplus width of the planned force clamp [assumed]
      max_iterations: 2000         # iLQG iterations per solve (a torque-mode final takes ~1000)
      tolerance: 1.0e-7            # relative cost change that ends a final solve
      stage_tolerance: 1.0e-4      # relative cost change that ends a continuation stage (the last is solved to `tolerance`)
      ranking_tolerance: 1.0e-4    # relative cost change that ends a burst-ranking solve
      gradient_tolerance: 1.0e-5   # ends a solve when the feed-forward step is this small
      starts:                      # cold-start families, all solved, cheapest plan kept
        pressure: [motor_only, terminal_burst]
        torque: [motor_only, precharge]
      burst_min_duration: 0.14     # s, terminal valve bursts tried: full command for the last
      burst_max_duration: 0.22     # s   d seconds, d from min to max in strides of periods
      burst_stride: 1              # periods
      burst_candidates: 2          # best-ranked bursts solved in full
      precharge_levels_mpa: [0.6, 0.62, 0.64, 0.66, 0.67]  # MPa, constant valve starts
      continuation_widths: [300.0, 100.0, 30.0, 10.0, 3.0]  # N, eps_F stages before the last
    execution:
      mode: feedforward            # feedforward | feedforward_scaled (x ff_gain_*) | feedback (gains below) | mpc (re-plans, docs/experiment.md)
      ff_gain_pressure: 1.0        # [-], P_ref multiplier of feedforward_scaled (paper's Fig. 6: 1.3)
      ff_gain_motor: 1.0           # [-], tau_m multiplier of feedforward_scaled (paper's Fig. 6: 1.4)
      feedback_prediction: true    # feedback predicts x over the command delay; false: plain gains
      feedback_gains: tracking     # tracking: TV-LQR gains holding the whole plan; plan: the iLQG's gains
      feedback_valve: true         # feedback on P_ref too (with the iLQG's gains: harmful, see docs)
      tracking:                    # weights of the tracking gains (per s, on the deviations)
        w_theta: 1.0e+4            # 1/(rad^2 s)
        w_theta_dot: 100.0         # s/rad^2
        w_valve: 1000.0            # 1/(MPa^2 s): keeps valve corrections moderate
        w_motor: 1.0               # 1/(N^2 m^2 s)
      pressure_filter_gain: 0.02   # feedback and mpc see the valve model's pressure, corrected by this much of each measurement (1: raw; docs/experiment.md)
      mpc:                         # execution.mode mpc: shrinking-horizon re-plans from the measured state
        rate_hz: 25.0              # re-plans per second of throw time
        max_iterations: 10         # iLQG iterations per re-plan (warm-started; 5 missed the torque-mode mild release by 24 mrad)
        deadline: 0.02             # s of wall time per re-plan; its commands apply from this far ahead (whole periods)
        min_steps: 10              # no re-plan for fewer remaining steps
        estimate: true             # re-plan with inertia, friction and force scale fitted online to the measured motion
        estimate_after: 50         # samples the online estimate needs before the re-plans use it
        cold_after: 120            # steps: the first re-plan from here on with the estimate in use also solves the rest from a cold start, the cheaper kept (0: never; lockstep only; docs/experiment.md)
        cold_precharge_levels_mpa: [0.64]  # MPa, the cold re-plan's precharge starts (each ~0.5 s of solving)
        hold_limit: 4.0            # s of wall time a lockstep stream waits for a due re-plan (below the plant's clock.wait_timeout)
        max_delay_ticks: 3         # periods: input delays 0 .. this the model does not know are estimated from the motion and compensated (0: none; docs/experiment.md)
      max_measurement_age: 0.02    # s, an older measurement: that feedback tick is feed-forward
      lead_time: 0.004             # s, commands are sent this far ahead of the time they apply at
      start_delay: 0.2             # s, first command applies this long after planning ends
      measurement_timeout: 0.2     # s, no joint state this long: refuse to start / abort a throw
      max_command_lag: 0.1         # s, a command due this long ago when the stream gets to it aborts the throw (planner paused)
      abort_deviation_theta: 1.0   # rad, |theta - theta_plan| beyond this aborts a throw (0: never)
      start_tolerance_theta: 0.01          # rad, the arm must rest this close to start.theta
      start_tolerance_theta_dot: 0.02      # rad/s
      start_tolerance_pressure_mpa: 0.01   # MPa

pam_plant:
  ros__parameters:
    lock_memory: false             # mlockall: keep every page in RAM, so that no page fault pauses the node (wall-clock timing)
    substeps: 4                    # RK4 substeps per control period (1 ms)
    command_timeout: 0.1           # s of plant time, no command this long during a throw -> safe state (lockstep: outside a plan's window)
    extra_delay_ticks: 0           # deliberate input delay for experiments, whole periods
    seed: 0                        # seed of the pressure-sensor noise: a sample's noise is set by it and its tick from the reset (lockstep: from the plan's start)
    clock:                         # who owns time (docs/interfaces.md, "Simulation time")
      mode: lockstep               # lockstep: the plant publishes /clock and waits for each tick's commands during a throw
                                   #   (run planner and monitor with use_sim_time); wall: ticks on the wall clock (real-time rehearsal)
      real_time_factor: 1.0        # lockstep, no throw streaming: plant seconds per wall second (0: as fast as possible)
      wait_timeout: 5.0            # s of wall time: lockstep, a throw's tick whose commands have not come for this long
                                   #   -> safe state (the plant's time stands still while it waits, so this is no
                                   #   physical delay; 0.1 s timed out a loaded planner mid-throw, 1 s one beside 3 CPU burners)
    mismatch:                      # deliberate plant-vs-model mismatch (docs/experiment.md)
      preset: nominal              # nominal | mild | hardware_like: a named preset below; custom: these values
      inertia_scale: 1.0           # [-], plant inertia = scale * model.inertia
      friction_scale: 1.0          # [-], plant viscous friction = scale * model.friction
      force_scale: 1.0             # [-], plant PAM force = scale * the model's (model.force_scale)
      pressure_noise_pa: 0.0       # Pa, std of Gaussian noise on the measured pressure (physics uses the true P)
      static_friction: 0.0         # N m, Coulomb friction torque added to model.coulomb_friction
    presets:
      nominal:                     # the plant is the model
        inertia_scale: 1.0
        friction_scale: 1.0
        force_scale: 1.0
        pressure_noise_pa: 0.0
        static_friction: 0.0
      mild:                        # a milder mismatch, where the throw's targets stay reachable
        inertia_scale: 1.05        #   for the true arm (docs/experiment.md, "Reachability")
        friction_scale: 1.2
        force_scale: 0.95
        pressure_noise_pa: 2000.0
        static_friction: 0.0
      hardware_like:               # errors of the paper's hardware size open loop (~80-90 mrad):
        inertia_scale: 1.2         #   inertia and friction misidentified, a weaker muscle
        friction_scale: 1.5        #   (wire slack, fit error) and a noisy pressure sensor
        force_scale: 0.9           #   (the paper's section V.B; docs/experiment.md, "The plant's presets")
        pressure_noise_pa: 2000.0
        static_friction: 0.0

pam_monitor:
  ros__parameters:
    lock_memory: false             # mlockall: keep every page in RAM, so that no page fault pauses the node (wall-clock timing)
    record_dir: runs               # where each throw's record folder is written (relative: to the monitor's working folder)
    end_margin: 1.0                # s, after the horizon: wait this long for 'finished' and the last samples, then close
    close_delay: 0.1               # s, keep recording this long after a throw finished (trailing messages)
    pre_roll: 1.0                  # s, messages from before the 'started' event (plan, early commands) go into the record
