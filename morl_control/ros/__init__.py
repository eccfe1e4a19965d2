"""The ROS 2 adapters: the agent node, the reconfiguration and run tools."""
