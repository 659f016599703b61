# Parameters of the recorder node (rosbag2 / MCAP written with rosbags).
recorder:
  ros__parameters:
    bag_path: ""                 # '' = runs/bag-<timestamp>
