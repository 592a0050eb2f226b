"""The preprocessor step that lets a goal-conditioned lerobot checkpoint run behind lerobot's
`PolicyServer`.

The server builds a policy's input from the client's named floats (`observation.state`), the
camera frames and the task, and nothing else: an `observation.environment_state` never reaches
the policy. A checkpoint trained with the goal as its environment state
(`scripts/train_sim_policy.py`) is therefore sent the goal joints after the arm's joints in the
state (the client's `ObservationLayout` with `goal=True`), and this step, first in the
checkpoint's saved preprocessor, splits them off again before normalization, as the environment
state the checkpoint was trained on: the goal's joints, or the goal minus the arm's joints
(`goal="error"`, what the script trains by default). lerobot loads it by
its module path (`GOAL_STEP_CLASS`), so the server's interpreter needs this package installed.

Imported only by lerobot's pipeline loader, in the server's process: it needs lerobot and torch.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from lerobot.configs.types import FeatureType, PipelineFeatureType, PolicyFeature
from lerobot.processor.pipeline import ObservationProcessorStep

from .lerobot_async import GOAL_FEATURE as ENV_STATE
from .lerobot_async import GOAL_STEP as GOAL_STEP_CLASS
from .lerobot_async import check_goal_input

STATE = "observation.state"


@dataclass
class GoalFromState(ObservationProcessorStep):
    """`observation.state` = [joints, goal] in; [joints] and `observation.environment_state` =
    [goal] out (the last `width` values), or [goal - joints] with `goal="error"` (the first
    `width` joints, in the units both come in: degrees from the client, as in the dataset)."""

    width: int = 5
    goal: str = "joints"

    def __post_init__(self) -> None:
        check_goal_input(self.goal, "GoalFromState")

    def observation(self, observation: dict) -> dict:
        state = observation[STATE]
        if state.shape[-1] < 2 * self.width:
            raise ValueError(
                f"observation.state has {state.shape[-1]} values; a goal-conditioned policy needs its "
                f"{self.width} joints and then the goal's {self.width}"
            )
        target = state[..., -self.width :]
        observation[STATE] = state[..., : -self.width]
        observation[ENV_STATE] = target - state[..., : self.width] if self.goal == "error" else target
        return observation

    def get_config(self) -> dict:
        return {"width": self.width, "goal": self.goal}

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        obs = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        if STATE in obs:
            width = obs[STATE].shape[0] - self.width
            obs[STATE] = PolicyFeature(type=FeatureType.STATE, shape=(width,))
        obs[ENV_STATE] = PolicyFeature(type=FeatureType.ENV, shape=(self.width,))
        return {**features, PipelineFeatureType.OBSERVATION: obs}


def insert_goal_step(checkpoint: str | Path, width: int = 5, goal: str = "joints") -> Path:
    """Put the step first in a saved checkpoint's preprocessor (`policy_preprocessor.json`),
    making the environment state the policy was trained on (`goal`: one of GOAL_INPUTS)."""
    GoalFromState(width, goal)  # refuses an unknown goal input here, not in the server
    path = Path(checkpoint) / "policy_preprocessor.json"
    doc = json.loads(path.read_text())
    steps = [s for s in doc["steps"] if s.get("class") != GOAL_STEP_CLASS]
    doc["steps"] = [{"class": GOAL_STEP_CLASS, "config": {"width": width, "goal": goal}}, *steps]
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path
