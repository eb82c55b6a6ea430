"""osp_ros: the ROS 2 face of osp (node, message conversion, bags, command line)."""
