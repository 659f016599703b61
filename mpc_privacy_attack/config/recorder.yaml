# Parameters of the recorder node (rosbag2 / MCAP written with rosbags).
recorder:
  ros__parameters:
    bag_path: ""                 # '' = runs/bag-<timestamp>; a path that exists is refused (never overwritten)
    max_bag_size: 1073741824     # bytes of message records (payload + 47 B each); then the bag is closed (0 = no limit)
    max_duration: 0.0            # seconds after the first recorded message; then the bag is closed (0 = no limit)
    side: all                    # plant (states, inputs: the truth) | cloud (what the cloud sees) | all (one domain)
