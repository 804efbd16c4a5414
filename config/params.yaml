# Default parameters of shape_estimator_node (see README.md, "The ROS 2 node", for the full table).
#   ros2 run shape_estimator shape_estimator_node --ros-args --params-file config/params.yaml
#   .venv/bin/shape_estimator_node --ros-args --params-file config/params.yaml -p solver:=shape_star
# "/**" applies to the node whatever its name or namespace.
/**:
  ros__parameters:
    # Input: float32_multi_array (layout [detections, keypoints, 3], rows (u, v, score)),
    # point_cloud2 (fields u, v, score: float32; detection, category: uint32) or
    # polygon_stamped (one detection, x = u, y = v, z = score). Read-only.
    input_type: float32_multi_array
    # best_effort (sensor data QoS: matches every publisher) or reliable. Read-only.
    input_qos: best_effort

    # Models: one file per category, absolute or relative to the package share directory.
    # PointCloud2 'category' values index this list; the other inputs use default_category.
    categories: [car, human]
    model_files: [config/models/car.yaml, config/models/human.yaml]
    default_category: car

    # Solver: shape_sharp (Shape#, outlier-robust, certified), shape_star (Shape*, certified,
    # no outliers), altern, robust_altern (local, not certified), bnb_l1, bnb_l2 (branch and bound).
    solver: shape_sharp
    noise_bound: 10.0           # pixels: largest inlier reprojection error (shape_sharp, robust_altern, bnb_l1)
    alpha: 0.0                  # lasso weight on the coefficients, eq. (11)
    gap_tolerance: 0.001        # relative gap, eq. (24), up to which an estimate counts as certified
    certify_time_limit_s: 1.0   # time budget per SDP solve / branch and bound; not certified in time -> WARN (0: none)
    sdp_fallback: false         # true: solve the SDP when the fast dual certificate search fails (slow)
    certify_evaluations: 0      # spectra of the certificate search before publishing (a car frame needs ~20);
                                # 0: publish at once, certify in the background (background_certify_evaluations)
    shape_prior: 1.0            # shape_sharp: weight of the prior toward the mean shape (0: none; see docs/camera.md)

    # Keypoint scores -> weights: binary (1), linear (score) or squared (score^2), for scores
    # above score_threshold; others (and score <= 0 or NaN u/v) are missing.
    score_threshold: 0.0
    score_to_weight: binary
    min_visible_keypoints: 0    # 0: the least that determines the unknowns, max(3, ceil((K + 5) / 2))
    # normalized: c / sum(c), sums to 1 (exemplar models); weak_perspective: c as estimated.
    coefficient_output: normalized

    # Object tracks: track ids, a shape fused per track, the track's prediction as an extra start.
    tracking: true
    track_persistent_ids: false # true: PointCloud2 detection ids persist across frames
    background_certify_evaluations: 150 # certify the newest frame of each track in a background process (0: off)
                                        # with this search budget, published on ~/certified. Read-only.

    # Online behaviour.
    queue_depth: 2              # frames waiting for the solver beyond its free slots (3 per solver process); the oldest is dropped when full
    solver_processes: 2         # worker processes solving frames in parallel (one per core); 0: in the node
    blas_threads: 1             # BLAS threads of the node and of each solver process (0: one per core). Read-only.
    max_detections: 32          # messages with more detections are rejected
    max_pixel_coordinate: 100000.0

    # Intrinsics (pixels). fx, fy > 0 make poses metric in the camera optical frame.
    # use_camera_info (read-only): the camera_info topic's instead (fx..cy ignored); frames are
    # answered with ERROR and no pose until the first CameraInfo arrives.
    fx: 0.0
    fy: 0.0
    cx: 0.0
    cy: 0.0
    use_camera_info: false
    # Frame id of the outputs when the input has none (Float32MultiArray, an empty header
    # frame id) and no CameraInfo gives one.
    frame_id: camera_optical_frame

    # Output.
    publish_markers: true
    marker_scale: 0.05          # sphere diameter in pose units (metres when metric, else pixels)
    diagnostics_period_s: 1.0   # health report on /diagnostics. Read-only.
    log_throttle_s: 5.0

    # Test aids only: sleep this long before each frame / background certificate (a slow solver / certifier).
    debug_solve_delay_s: 0.0
    debug_certify_delay_s: 0.0
