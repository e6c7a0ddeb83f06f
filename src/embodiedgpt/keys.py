"""Observation and batch keys shared by environments, recorded datasets, policies and the server (LeRobot names)."""

OBS_IMAGE_PREFIX = "observation.images."
OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
ACTION = "action"
TASK = "task"
SUCCESS = "success"
NEXT_SUCCESS = "next.success"  # a frame's column in a recorded dataset: did the step reach the goal
ACTIVE = "active"  # the evaluation harness's batched observation: which rows are still in their episode (bool)


def image_key(camera: str) -> str:
    """The observation key of one camera's image: `observation.images.<camera>`."""
    return OBS_IMAGE_PREFIX + camera


# the cached parts of an observation, as batches of behaviour cloning carry them (control/policy.py)
OBS_FEATURES = "observation.features"  # the frozen [z_instance, z_global]
OBS_GLOBAL_FEATURES = "observation.global_features"  # z_global alone
OBS_VISUAL_TOKENS = "observation.visual_tokens"  # the vision encoder's tokens, for a fine-tuned instance encoder
FORMER_INPUT_IDS = "former_input_ids"  # the Embodied-former's text (the plan), tokenised
FORMER_ATTENTION_MASK = "former_attention_mask"
