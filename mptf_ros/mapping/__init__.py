"""From loop candidates to a corrected map: the GTSAM pose graph (:mod:`.pose_graph`), the
stamped stream around it that the ``pose_graph`` node and replay run (:mod:`.loop_closure_graph`),
KISS-ICP odometry (:mod:`.odometry`) and ``mptf slam`` (:mod:`.slam`, its files in
:mod:`.slam_files`)."""
