# Parameters of the mptf_ros pose_graph node (`ros2 launch mptf_ros pose_graph.launch.py`).
# Every setting with its default; generated from mptf_ros/config.py (one schema).
/**:
  ros__parameters:
    # nav_msgs/Odometry input (best-effort subscription: takes reliable and best-effort publishers)
    odom_topic: /odom
    # std_msgs/Float64MultiArray loop candidates (README, message layout)
    candidates_topic: /mptf/loop_candidates
    # nav_msgs/Path of the optimised keyframes (transient local)
    path_topic: /mptf/optimized_path
    # visualization_msgs/MarkerArray: loop closures on the optimised path
    markers_topic: /mptf/pose_graph_markers
    # frame of the published path, markers and map; empty: map_frame
    frame_id: ""
    # candidates need a registration fitness of at least this (NaN fails); 0: any candidate with a pose
    min_fitness: 0.3
    # loop factors taken from one candidate message at most, best first
    max_loops_per_query: 1
    # loop factor kernel: cauchy | huber | geman_mcclure | tukey | none
    robust_kernel: cauchy
    # kernel width in sigmas of the loop noise
    robust_param: 1.0
    # standard deviation of one odometry step between keyframes: metres, radians
    odometry_sigmas: [0.1, 0.01]
    # standard deviation of a loop closure: metres, radians
    loop_sigmas: [0.2, 0.02]
    # metres travelled between graph keyframes
    keyframe_distance: 1.0
    # radians turned between graph keyframes
    keyframe_angle: 0.2
    # publish the path every n new keyframes (always after a loop)
    publish_every_n_keyframes: 10
    # write the optimised trajectory here (TUM format) on shutdown; empty: do not
    trajectory_path: ""
    # frame of the corrected odometry and parent of the map-to-odom correction
    map_frame: map
    # geometry_msgs/TransformStamped map -> odometry frame, one per odometry message
    map_to_odom_topic: /mptf/map_to_odom
    # nav_msgs/Odometry: every odometry message corrected by the newest map-to-odom
    corrected_odom_topic: /mptf/odometry
    # also broadcast map -> odometry frame on TF (when tf2_ros is importable)
    publish_tf: true
    # sensor_msgs/PointCloud2 of the optimised keyframe centres (transient local)
    map_topic: /mptf/map
    # PLY file the ~/save_map service writes (optimised keyframe centres)
    map_path: "map.ply"
    # skip a candidate whose T_match_query moves further than this (m): a loop claims one place (the recognizer verifies up to 9 m)
    max_loop_translation: 30.0
    # skip a loop whose squared Mahalanobis distance from the graph's estimate (its covariance plus loop_sigmas, 6 dof) exceeds this; 40: a chance under 1e-6 for a loop the model explains; 0: no gate
    loop_gate_chi2: 40.0
    # loops taken a second at most (a burst of one second's worth); the excess is skipped and counted; 0: no limit
    max_loops_per_second: 10.0
    # publish /diagnostics (counters of what was skipped) every diagnostics_period_s
    publish_diagnostics: true
    # seconds between /diagnostics messages
    diagnostics_period_s: 1.0
    # seconds between repeated warnings about skipped messages
    log_throttle_s: 5.0
