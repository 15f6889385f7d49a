# Parameters of the mptf_ros place_recognizer node and of `mptf replay --config`.
# Every setting with its default; generated from mptf_ros/config.py (one schema).
/**:
  ros__parameters:
    # sensor_msgs/PointCloud2 input (sensor-data QoS) (node only)
    cloud_topic: /points
    # nav_msgs/Odometry matched to clouds by stamp (poses for distance keyframes, markers, localization tracking); empty: none (node only)
    odom_topic: ""
    # seconds; the largest stamp gap between a cloud and its odometry pose
    odom_tolerance_s: 0.1
    # geometry_msgs/PoseWithCovarianceStamped input in localization (frame map_frame): where the robot is, e.g. /initialpose from RViz's 2D Pose Estimate; tracking starts from it; empty: none (node only)
    initial_pose_topic: ""
    # x, y, z (m), roll, pitch, yaw (rad) of the LiDAR in the odometry's child (base) frame; LiDAR pose = odometry pose * this; candidate poses are given in the base frame
    lidar_to_base: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    # PointCloud2 field read as intensity; auto: reflectivity where a cloud has it (ouster-ros: its intensity is the signal in photon counts), else intensity; empty: geometry only
    intensity_field: auto
    # sensor preset (docs/sensors.md); auto: detected from the first clouds (rings, elevations, intensity range), and with mptf the shipped model that fits it
    sensor: auto
    # clouds with fewer points within the sensor's range are skipped and counted, never inserted
    min_points: 1000
    # metres; a cloud whose points (90th percentile of the horizontal range) do not reach this far is degenerate (a blocked or covered LiDAR): skipped and counted, never inserted
    min_extent: 5.0
    # a cloud covering fewer 1 m x 1 m cells seen from above is degenerate: skipped and counted, never inserted
    min_occupied_cells: 200
    # mptf (the TorchScript network) | scan_context (training free)
    descriptor: mptf
    # TorchScript model of the mptf descriptor; empty: the shipped model that fits the sensor (models/mptf_synthetic.pt: nuScenes, HDL-32E, VLP-16/32C, Pandar64/XT32, Ouster OS0/OS1/OS2; mptf_synthetic_kitti.pt: KITTI, HDL-64E; docs/sensors.md)
    model_path: ""
    # torch device of the mptf descriptor: auto (cuda when present, else cpu) | cpu | cuda
    device: auto
    # torch CPU threads of the mptf descriptor; 0: the cores, one fewer when verification.icp (the GICP worker's)
    cpu_threads: 0
    # mapping: query, then insert | localization: query the loaded database only
    mode: mapping
    # candidates per keyframe at most, best first
    # top_k: 5  (by mode: mapping 5, localization 10; uncomment to fix it for every mode)
    # accept a match under this descriptor distance; negative: the descriptor's default (mptf: the model file's, 1.0 for the shipped nuScenes file, 1.1 for the KITTI one, else 0.8; scan_context 0.2), widened by 1.25 in localization (verification decides) and by 1.4 there in a map of another sensor
    distance_threshold: -1.0
    # seconds; entries newer than this before the query are not matched
    exclude_recent_s: 30.0
    # the newest keyframes inserted are not matched either
    exclude_recent_frames: 50
    # FAISS index: flat (exact) | ivf | hnsw (large maps)
    index: flat
    # with verification.icp, publish a candidate that could not be checked (no cloud of its match kept or saved with the map, an unreadable one, no verification worker) without a pose (NaN); false: drop it; counted in unverified either way
    # publish_unverified: true  (by mode: mapping true, localization false; uncomment to fix it for every mode)
    # every n-th usable cloud is a keyframe (without poses)
    keyframe_every_n: 1
    # metres; with poses, a cloud is a keyframe after travelling this far (0: use keyframe_every_n)
    keyframe_distance: 0.0
    # descriptor database file, loaded at start if it exists and saved; empty: in memory
    database_path: ""
    # also save the database every n keyframes (0: only on shutdown and service)
    save_every_n_keyframes: 100
    # std_msgs/Float64MultiArray loop candidates (README, message layout); a relative name is resolved in the node's namespace (node only)
    candidates_topic: /mptf/loop_candidates
    # visualization_msgs/MarkerArray of the loop closures (with odom_topic and publish_markers) (node only)
    markers_topic: /mptf/loop_markers
    # geometry_msgs/PoseWithCovarianceStamped: in localization mode, the robot's (base) pose in the map for every keyframe with a verified candidate (remap it to /initialpose for Nav2) (node only)
    map_pose_topic: /mptf/map_pose
    # frame_id of the map poses: the frame of the map's keyframe poses (node only)
    map_frame: map
    # also publish lio_loop/loop_closure_detection: [query_stamp, match_stamp] (LIO-SAM) (node only)
    lio_sam_compat: false
    # publish /mptf/loop_markers (MarkerArray) when poses are known (node only)
    publish_markers: true
    # publish /diagnostics every diagnostics_period_s (node only)
    publish_diagnostics: true
    # seconds between /diagnostics messages (node only)
    diagnostics_period_s: 1.0
    # seconds between repeated warnings about bad or sparse clouds (node only)
    log_throttle_s: 5.0
    # GICP check
    verification:
      # register the best candidates (max_candidates) with GICP from their yaw: fills x..qw and fitness and drops those that fail the checks; false: yaw only, pose and fitness NaN. Keyframes of a loaded map are checked against the clouds saved beside it (<map>.clouds/); without those, unverified (NaN pose)
      icp: true
      # share of query points with a match point within inlier_distance needed to accept (localization: scans up to 9 m apart, driven the other way, overlap less)
      # min_fitness: 0.5  (by mode: mapping 0.5, localization 0.4; uncomment to fix it for every mode)
      # metres; a registered query point within this of a match point is an inlier
      inlier_distance: 0.5
      # metres; voxel grid of the keyframe clouds kept for registration
      voxel_size: 0.5
      # weakest translation direction of the GICP Hessian per inlier needed to accept: refuses registrations that slide (a straight street of walls, a tunnel); 0: fitness only
      min_constraint: 8.0
      # GICP iterations at most on clouds of 3x voxel_size, before the fine registration (0: fine only)
      coarse_iterations: 15
      # fitness a candidate needs after the coarse registration (inliers within twice inlier_distance) to be refined; below, it is rejected early
      coarse_min_fitness: 0.5
      # also start GICP from the bird's-eye translation that overlays the clouds best, with the signature yaw and its opposite (scans metres apart, other lane the other way); the best coarse fitness wins
      start_hypotheses: true
      # when the coarse registration fails, search the yaw too (36 steps of 10 deg, each with its bird's-eye translation) and register again: for localising in a map driven another way; about 40 ms more per rejected candidate; the best 3 candidates of a keyframe only
      # yaw_search: false  (by mode: mapping false, localization true; uncomment to fix it for every mode)
      # metres; a registration that puts the two scans further apart is not the same place (the loop radius of the evaluation): dropped; 0: no limit
      max_translation: 9.0
      # GICP iterations at most on the voxel_size clouds
      fine_iterations: 10
      # keyframe clouds kept in memory; older ones are spilled to cache_dir
      max_clouds_in_memory: 2000
      # spilled keyframe clouds kept on disk (about 70 kB each); beyond, the oldest are deleted and their keyframes can no longer be verified
      max_clouds_on_disk: 20000
      # folder for spilled keyframe clouds; empty: $MPTF_CACHE_DIR or ~/.cache/mptf_ros/keyframes
      cache_dir: ""
      # MB of keyframe clouds kept prepared for GICP (covariances, KD-tree: about 1.3 MB a nuScenes keyframe); others are prepared again when matched
      prepared_cache_mb: 256.0
      # only the best this many candidates of a keyframe are registered (and can be published); localization stops at the first that passes
      # max_candidates: 2  (by mode: mapping 2, localization 10; uncomment to fix it for every mode)
      # localization while localised (a verified pose in the last 10 keyframes): at most this many are checked, the map keyframe nearest the predicted pose first (added when the descriptor did not propose it), then the candidates within 20 m of it, nearest first, each from the predicted pose; lost, max_candidates
      tracked_candidates: 3
      # keyframes waiting for verification at most (live node, replay --rate); beyond, the oldest waiting keyframe is handled by on_overflow
      queue_size: 10
      # drop: the oldest waiting keyframe's candidates are dropped | publish_unverified: published without a pose (NaN); counted either way
      on_overflow: drop
