"""How a LeRobot policy's input keys map to an env's observation (``hgar_policy.evaluation.lerobot_agent.plan``), and
the keys it cannot be given, refused by name. Needs no LeRobot (the rest is in ``tests/test_lerobot.py``)."""

from types import SimpleNamespace

import pytest

from hgar_policy.evaluation.lerobot_agent import plan


def _feature(*shape):
    return SimpleNamespace(shape=shape)


def test_a_policy_s_inputs_map_to_the_env_s_observation_or_are_refused_by_name():
    obs_type, kwargs, sources = plan("HGAR-PushT-v0", {"observation.image": _feature(3, 84, 84),
                                                       "observation.state": _feature(2)})
    assert obs_type == "pixels_agent_pos" and kwargs == {"observation_width": 84, "observation_height": 84}
    assert sources["observation.image"] == "pixels" and sources["observation.state"] == "agent_pos"
    obs_type, kwargs, sources = plan("HGAR-AlohaMouse-v0", {"observation.images.top": _feature(3, 96, 96),
                                                            "observation.state": _feature(7),
                                                            "observation.environment_state": _feature(7)})
    assert obs_type == "pixels_agent_pos" and kwargs == {"image_size": 96, "cameras": ("top",), "environment_state": True}
    assert sources["observation.images.top"] == "pixels_top"
    assert plan("HGAR-AlohaMouse-v0", {"observation.state": _feature(7),
                                       "observation.environment_state": _feature(7)})[0] == "state"
    with pytest.raises(ValueError, match="cannot provide the LeRobot policy's inputs observation.velocity: "
                                         ".*the policy reads observation.image, observation.velocity"):
        plan("HGAR-PushT-v0", {"observation.image": _feature(3, 96, 96), "observation.velocity": _feature(2)})
    with pytest.raises(ValueError, match=r"inputs observation.images.front"):
        plan("HGAR-AlohaMouse-v0", {"observation.images.front": _feature(3, 96, 96)})
    with pytest.raises(ValueError, match=r"observation.image \[3, 96, 64\]"):
        plan("HGAR-PushT-v0", {"observation.image": _feature(3, 96, 64)})


def test_a_pusht_m_policy_with_a_six_value_environment_state_is_given_the_block_pose_then_the_goal_s():
    six = plan("HGAR-PushT-M-v0", {"observation.state": _feature(2), "observation.environment_state": _feature(6)})[2]
    three = plan("HGAR-PushT-M-v0", {"observation.state": _feature(2), "observation.environment_state": _feature(3)})[2]
    assert six["observation.environment_state"] == "block_goal_pose"
    assert three["observation.environment_state"] == "block_pose"  # an export made before the goal was added
    import numpy as np
    import torch

    from hgar_policy.evaluation.lerobot_agent import LeRobotAgent

    agent = LeRobotAgent.__new__(LeRobotAgent)  # its input mapping alone, without a LeRobot policy
    agent.inputs, agent.sources, agent._torch = dict.fromkeys(six), six, torch
    info = {"block_pose": np.array([3.0, 4.0, 5.0]), "goal_pose": np.array([6.0, 7.0, 8.0]), "instruction": "go"}
    batch = agent._batch({"agent_pos": np.array([[1.0, 2.0]])}, info, 0)
    assert batch["observation.environment_state"].tolist() == [[3.0, 4.0, 5.0, 6.0, 7.0, 8.0]]
    assert batch["observation.state"].tolist() == [[1.0, 2.0]] and batch["task"] == ["go"]
