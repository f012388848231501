# ROS bags (ROS1 .bag files or ROS2 bag folders), read without a ROS installation.
# Two traversals:  --set dataset.reference=REF.bag --set dataset.working=WORK.bag
# One bag, split in time:  --set dataset.path=RUN.bag (--set dataset.split=0.5)
# Topics left null are found by message type; name them when the bag has several.
dataset:
  kind: rosbag
  sync_tolerance_s: 0.1       # a scan or image farther than this (s) from a view is not paired with it
  rosbag:
    laser_topic: null         # e.g. /scan (sensor_msgs/LaserScan)
    camera_topics: null       # e.g. [/camera1/image_raw/compressed, /camera2/image_raw]
    pose_topic: null          # e.g. /odom, /amcl_pose, or tf (with tf_frames)
    tf_frames: [map, base_link]
    view_every_m: null        # e.g. 0.5: one view every half metre instead of one per pose message
    view_every_s: null
