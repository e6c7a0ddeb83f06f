"""Observation and batch keys shared by environments, recorded datasets, policies and the server (LeRobot names)."""

OBS_IMAGE_PREFIX = "observation.images."
OBS_STATE = "observation.state"
OBS_ENV_STATE = "observation.environment_state"
ACTION = "action"
TASK = "task"
SUCCESS = "success"


def image_key(camera: str) -> str:
    """The observation key of one camera's image: `observation.images.<camera>`."""
    return OBS_IMAGE_PREFIX + camera
