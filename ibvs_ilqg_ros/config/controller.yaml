# Defaults of controller_node, the only place they are written (ibvs_ilqg_ros/ibvs_ilqg_ros/nodes/controller_node.py
# declares each with a description and a range). Core parameters carry the names of
# ControllerConfig's fields (ibvs_ilqg_ros/ibvs_ilqg_ros/core/config.py) and the paper's values (Wu et al. 2020,
# section 4; docs/spec.md §6), with T = 0.15 s, the choice of docs/spec.md §6.
controller_node:
  ros__parameters:
    # --- the iLQG-NMPC core (docs/spec.md §2-6) ---
    mode: robust               # robust (the default: feature kept in view) | paper.
                               # mode writes its preset (core/config.py MODE_PRESETS) into
                               # constraints, WN, max_iterations, second_guess, step_iterations
                               # and step_time_budget, which are therefore not written here;
                               # ros2 param get shows them. An explicit value (params file, -p,
                               # a set after mode) wins.
    N: 20                      # prediction steps (1..100)
    T: 0.15                    # sampling period (s), docs/spec.md §6 choice
    h: 1.0                     # camera height above the feature plane (m)
    cost: lorentzian           # lorentzian | quadratic (eq 10)
    W1: [1.0, 3.0, 0.5]        # diagonal of W1 (Lorentzian cost)
    Rw: [0.05, 0.05]           # diagonal of Rw
    W2: 0.01                   # weight of the stage log term
    r: 0.001                   # offset inside the log
    Qw: [2.0, 2.0, 2.0]        # quadratic cost, diagonal of Qw
    Pw: [1.0, 1.0, 1.0]        # quadratic cost, diagonal of Pw
    L1: 2                      # dual: iLQG iterations per dual update
    L2: 5                      # dual: dual updates per control step
    dual_rate: 0.1             # 'a' of the dual update (docs/spec.md §5 choice)
    u_min: [-1.0, -1.0]        # lower bounds of (v, w) (m/s, rad/s)
    u_max: [1.0, 1.0]          # upper bounds of (v, w)
    tol_cost: 1.0e-9           # stop on a relative cost reduction below this
    tol_grad: 1.0e-6           # stop on a feedforward step below this
    mu_init: 0.0               # Levenberg-Marquardt regularisation at a cold start
    mu_min: 1.0e-6             # regularisation below this is set to 0
    mu_max: 1.0e+10            # regularisation above this fails the solve
    mu_factor: 1.6             # growth factor of the regularisation step
    line_search_factor: 0.5    # shrink factor of the backtracking line search
    line_search_steps: 10      # trial steps of the line search
    accept_ratio: 0.1          # accept a step when actual / expected reduction exceeds this
    second_order: true         # iLQG with the model's second derivatives (false: iLQR)
    warm_start: true           # start each solve from the previous plan shifted by one step
    margin: 25.0               # robust: px kept between the feature and the image border (the
                               # plan's Euler model, eq 9, errs by up to ~10 px per fast step)
    margin_growth: 0.1         # robust: the margin grows by this share of the planned pixel
                               # distance from the current feature (calibration error scales)
    feature_radius: 0.0        # robust: m of ground around the feature point kept in the
                               # image (a 0.5 m marker flat on the ground: 0.36, with a
                               # margin below 23 px for the paper's target; 0: a point)
    y_min: 0.02                # robust: smallest normalised y of a predicted state
    al_mu: 0.1                 # robust: augmented-Lagrangian penalty, first outer iteration
    al_phi: 10.0               # robust: penalty growth per outer iteration
    al_iterations: 150         # robust: outer (multiplier) iterations per control step, a cap:
                               # the step's budget is step_iterations (robust preset: 1000, a
                               # cold start near the goal can need several hundred; ~60 ms)
    al_tol_px: 0.5             # robust: excess (px) below which the exact projection takes over
    # robust only (paper mode never reads them):
    al_inner_iterations: 10    # robust: iLQG iterations of each outer iteration after the 1st
    stall_px: 5.0              # robust: a plan ending this far from the target (px) stalled
    guess_iterations: 10       # robust: iLQG iterations per inner solve of the second guess
    feasibility_tol_px: 1.0e-6 # robust: a plan beyond the pixel bounds by more is infeasible
    stall_progress: 0.0        # robust: a stalled plan removes less than this pixel-error share
    # --- what the base does (core/policy.py, core/actuation.py; docs/robust_mode.md) ---
    actuation_delay: 0.0       # s from sending cmd_vel to its effect; the plan starts from the
                               # state predicted over this plus the image age (now - stamp)
    a_max: 0.0                 # m/s^2, the base's acceleration limits as constraints of the
    alpha_max: 0.0             # rad/s^2 plan (0 = unlimited), as in Nav2's velocity smoother
    depth_slack: 3.0           # m: the plan keeps the feature depth h / y within the larger of
    depth_ratio: 1.5           # the approach's start depth + depth_slack and x depth_ratio; half
                               # that allowance again: diverged, the robot stops (ERROR)
    max_depth: 0.0             # m: absolute cap on the plan's feature depth (0 = none)
    heading_fade: 2.0          # robust: beyond 2 x the target depth the heading weight fades as
                               # (2 Z* / Z)^2: far away, approach first, turn when close
    heading_hysteresis_deg: 30.0 # robust: a heading error past 180 deg keeps the way round of the
                               # previous solve up to 180 + this (deg; 0: wrapped each solve)
    # --- target posture (paper: (x*, y*, theta*) = (0, 0.35, pi/4)) ---
    target_type: normalized    # normalized: target_x, target_y | pixel: target_px, target_py
    target_x: 0.0
    target_y: 0.35
    target_px: 320.0           # pixel target, through CameraInfo K (paper K: (0, 0.35))
    target_py: 50.125
    target_theta: 0.7853981633974483   # theta* (rad, paper convention), pi/4
    yaw0: 0.0                  # odometry yaw of the paper's theta = 0 (docs/spec.md §7)
    # --- the node ---
    input: pixels              # pixels: subscribe feature | normalized: feature/normalized
    trigger: on_feature        # on_feature: one solve and one cmd_vel per feature | timer
    cmd_vel_stamped: false     # true: cmd_vel is a TwistStamped stamped with the answered image
                               # (Nav2, ros2_control); false: Twist. Fixed at start-up
    rate: 10.0                 # solve rate with trigger = timer (Hz)
    feature_timeout: 0.5       # s without a feature: the feature is lost, send zero and hold
    odom_timeout: 0.5          # s without odometry: send zero and hold
    sync_timeout: 0.1          # s to wait for the odometry (stamp >= the feature's) and the
                               # first camera_info of a feature (0: do not wait)
    stop_at_goal: true         # hold still inside the goal tolerance (else keep regulating)
    goal_tolerance_px: 0.4     # goal reached below this pixel error ...
    goal_tolerance_deg: 0.15   # ... and this heading error (deg),
    settle_tolerance_px: 0.8   # or after settle_steps in a row below this pixel error ...
    settle_tolerance_deg: 0.25 # ... and this heading error (a unicycle fixes the last tenth of a
    settle_steps: 15           # degree only by a parking manoeuvre: better parked; 0 = off)
    resume_tolerance_px: 0.9   # at the goal, resume after resume_steps in a row above this
    resume_tolerance_deg: 0.28 # pixel error or this heading error (deg): inside the 1 px, 0.3
    resume_steps: 5            # deg success tolerance, so it never stays parked outside it
    diagnostics_period: 0.5    # s between /diagnostics messages while the status is unchanged
    # --- safety (docs/reliability.md) ---
    v_limit: 1.0               # the base's hardware limit |v| (m/s, docs/spec.md §5); read-only:
    w_limit: 1.0               # ... and |w| (rad/s); u_min, u_max must stay within, around 0
    feature_tolerance_px: 10.0 # px a feature may lie outside the camera_info image; farther:
                               # refused (zero cmd_vel, ERROR on /diagnostics)
    stamp_tolerance: 5.0       # s between a feature's or odometry's stamp and the node clock;
                               # farther: refused
    # --- the feature filter (feature_filter.py; docs/robust_mode.md) ---
    filter_gain: [0.1, 0.1, 0.1]   # (x, y, theta) gains in (0, 1]: 0.1 averages 0.5 px noise
                                   # that WN = 2000 would turn into ~20 px of jitter; [1, 1, 1]
                                   # feeds the raw measurement (the paper's controller)
    filter_predict: true       # predict with the last cmd_vel along the exact arc (no lag)
    filter_track_px: 5.0       # the estimate stays within 5 px of the measured feature: noise
                               # is averaged, a prediction's bias (calibration) is not kept
    filter_track_deg: 2.0      # and within 2 deg of the measured heading
    # --- a base that is not what it is told (core/base_estimate.py; docs/robust_mode.md) ---
    frame_late: 0.5            # a frame 0.5 T past its expected time is late: the node steps
                               # without it (the policy's dead reckoning); 0 = never
    dead_reckoning_time: 1.0   # s: a missing frame is planned from the estimate moved by the
                               # commands sent, this long after the last feature; then zero
    identify_base: true        # identify the base's gains and delay online (actuation_delay is
                               # the prior), used as identified
    base_gain_min: 0.5         # identified gains are used within [base_gain_min, base_gain_max]
    base_gain_max: 1.5
    base_delay_max: 0.5        # s: largest delay considered
    base_gain_prior_std: 0.1   # the gains' prior: 1 within this
    base_delay_prior_std: 0.05 # s: the delay's prior: actuation_delay within this
    identify_pitch: true       # identify the camera's pitch online (core/camera_pitch.py) and
                               # level the features and the target with it
    horizon_band: 0.1          # a feature measured up to this (normalised y) below y_min, at
                               # or above the horizon, is taken at y_min until the pitch is
                               # identified (0.1 covers a pitch of 5.7 deg); 0: refused
