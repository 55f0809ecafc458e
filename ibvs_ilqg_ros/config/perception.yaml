# Defaults of perception_node (the only place they are written); descriptions and ranges are
# declared in ibvs_ilqg_ros/ibvs_ilqg_ros/nodes/perception_node.py, the perception section of msg_conventions.md
# explains them.
perception_node:
  ros__parameters:
    threshold_mode: local      # fixed | otsu (per searched region) | local (halfway from its median to 255)
    threshold: 128             # grey level; bright blob: > threshold, dark blob: <= threshold
    polarity: bright           # bright | dark blob on its background
    min_area: 20.0             # px, smallest accepted blob (thresholded pixels)
    max_area: 40000.0          # px, largest accepted blob
    min_circularity: 0.3       # 4 pi A / P^2 of the outline: disc 0.9, ground disc seen at 3 m 0.5
    min_contrast: 40.0         # grey levels between a blob's mean and its surroundings
    min_snr: 3.0               # that contrast over the surroundings' standard deviation
    roi_half_size: 40          # px, window searched around the last detection; 0 = whole frame
    coarse_factor: 4           # max-pooling factor of the whole-frame search; 1 = none
    reject_border: true        # a blob cut by the image edge is not a detection (biased centroid)
    publish_debug_image: false # annotated bgr8 image on feature/debug_image
    warn_period_s: 2.0         # s, throttle of repeated warnings
    camera_info_grace_s: 2.0   # s after the first image: a CameraInfo still missing is warned
    diagnostic_period_s: 1.0   # s, period of the /diagnostics status (also sent on change)
    image_timeout_s: 2.0       # s without an image before the status says so
    image_reliability: auto    # QoS of the image subscription (msg_conventions.md): auto
                               # (reliable when every image publisher is) | reliable |
                               # best_effort (a lost UDP fragment drops a whole large frame)
    image_depth: 1             # keep-last depth: 1 = always the newest frame, no backlog
    feature_type: disc         # disc (blob tracker) | aruco (the marker of aruco_id)
    aruco_id: 0
    aruco_dictionary: 4X4_50   # OpenCV DICT_4X4_50
    initial_pixel: [-1.0, -1.0]  # raw pixel (u, v) of the disc in the first frame (moved with the robot until the first lock); negative = none
    gate_px: 2000.0            # px around the predicted position a detection must lie in; wider than
                               # the image: any jump followed. Among look-alikes of the disc: 12
    max_coast: 5               # frames without a detection over which the gate grows by gate_px
    camera_height: 1.0         # m above the ground: with odom's velocities, predicts the disc's motion
