"""The ROS layer of every node: entry points, parameters, topics and QoS, domains, message conversions."""
