# sim_node defaults: the paper's scenario (docs/spec.md §6). The only place these defaults are written;
# ranges and descriptions are in ibvs_sim_ros/ibvs_sim_ros/nodes/sim_node.py, documented in msg_conventions.md.
sim_node:
  ros__parameters:
    # stepping
    mode: realtime            # realtime | simtime | lockstep
    rate: 6.666666666666667   # Hz, 1/T with the controller's T = 0.15 s: one sim period per control step
    frame_prefix: ''          # prefix of every frame id: 'r1/' gives r1/odom, r1/base_link, ...
    cmd_vel_type: auto        # auto (the type of the first cmd_vel publisher) | twist | stamped
    speed: 0.0                # simtime: multiple of real time (0 = as fast as possible);
                              # lockstep: at most this multiple (0 = as fast as answered)
    lockstep_late_answer: 0.5 # lockstep: a dropped frame's step waits for a cmd_vel this share of
                              # the period after the frame's time (a controller's late-frame step)
    lockstep_timeout: 2.0     # lockstep: wall s to wait for the answer to an image, then use the last command
    cmd_timeout: 0.5          # s (stepping clock and wall time): no command for longer stops the robot
    # initial state
    initial_state_source: paper   # paper: initial_state (x, y, theta) | pose: initial_pose (X, Z, theta)
    initial_state: [0.5, 0.1, 0.0]
    initial_pose: [-5.0, -10.0, 0.0]
    # world
    features: [0.0, 0.0]      # ground points X, Z (m), flattened pairs; the first one is the ground truth's
    camera_height: 1.0        # m above the feature plane
    # camera (docs/spec.md §1)
    fx: -542.5
    fy: -542.5
    cx: 320.0
    cy: 240.0
    width: 640
    height: 480
    encoding: mono8           # mono8 | bgr8 | rgb8
    disc_radius_px: 6.0       # px, when disc_radius_m is 0
    disc_radius_m: 0.0        # m, > 0: draw a ground disc of this radius (shrinks with distance)
    background: 0
    foreground: 255
    noise_sigma: 0.0          # grey levels, Gaussian pixel noise
    seed: 0                   # seed of the noise and the frame drops; -1 = unseeded
    # hardware limits (docs/spec.md §5: |v| <= 1 m/s, |w| <= 1 rad/s)
    v_max: 1.0
    w_max: 1.0
    a_max: 0.0                # m/s^2, 0 = unlimited
    alpha_max: 0.0            # rad/s^2, 0 = unlimited
    cmd_delay: 0.0            # s from a cmd_vel's arrival to its effect (sim time in simtime/lockstep)
    # the base's response: it moves at gain x the commanded (clamped) speed (calibration error)
    linear_gain: 1.0
    angular_gain: 1.0
    # frames the camera loses (the image is not published; the base keeps the last command)
    frame_drop_rate: 0.0      # probability per frame, seeded by seed
    frame_drop_burst: 0       # frames lost in a row once (0 = no burst)
    frame_drop_burst_start: 0.0   # s of simulated time: the burst starts at the first step from here
    # calibration error: CameraInfo reports fx, fy times this, images are rendered with fx, fy
    camera_info_focal_scale: 1.0
    camera_pitch: 0.0         # deg, the camera pitched down (ground truth stays the level camera's)
    period_jitter: 0.0        # s, simtime/lockstep: each step lasts 1/rate + uniform(-A, A)
    # calibration error: CameraInfo reports cx, cy plus this (px), images use cx, cy
    camera_info_principal_offset: [0.0, 0.0]
    # lens: the images are rendered through it and CameraInfo publishes it (common/camera.py)
    distortion_model: plumb_bob       # plumb_bob | rational_polynomial | equidistant
    distortion_coeffs: [0.0, 0.0, 0.0, 0.0, 0.0]   # OpenCV order; all zero = ideal lens
    # scene (core/render.py): plain = the feature on background; cluttered = textured floor,
    # light gradient, read + shot noise, motion blur, distractors (placed from seed)
    scene: plain
    distractors: 3            # cluttered: ground blobs of the feature's size and brightness
    occlusion: 0.0            # fraction of the feature's image width behind a bar, 0 = none
    exposure_s: 0.005         # cluttered: s of exposure, motion blur from the robot's motion
    # feature: disc, or an ArUco marker centred on the first feature
    feature_type: disc        # disc | aruco
    aruco_id: 0
    aruco_dictionary: 4X4_50  # DICT_4X4_50 of OpenCV
    marker_size_m: 0.5        # m, side of the marker's black square
    marker_orientation: flat  # flat (on the ground) | upright (standing on the floor)
    marker_heading: 0.7853981633974483   # upright: faces a camera at this heading (rad), pi/4
