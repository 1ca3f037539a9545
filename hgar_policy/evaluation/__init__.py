"""Closed-loop evaluation of any agent, above the policy: the agents it drives (``agents``: an H-GAR
policy, the scripted expert, random actions, any object with ``select_action`` or ``predict``; a LeRobot
policy in ``lerobot_agent``), the episodes and their metrics with ``hgar eval`` (``evaluate``), and what a
run writes and ``hgar compare`` (``report``)."""
