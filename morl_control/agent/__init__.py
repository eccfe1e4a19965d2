"""The agent without ROS: the episode protocol (:class:`~morl_control.agent.core.AgentCore`), its settings,
its log parts, its retraining and its state files. The ROS node (``morl_control.ros.agent_node``) decodes
messages, hands them to the core with the time, and publishes what the core returns.
"""
