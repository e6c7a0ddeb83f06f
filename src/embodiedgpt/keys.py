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


def camera_of(key: str) -> str:
    """Inverse of `image_key`."""
    if not key.startswith(OBS_IMAGE_PREFIX):
        raise KeyError(f"{key!r} is not an image key (expected {OBS_IMAGE_PREFIX}<camera>)")
    return key[len(OBS_IMAGE_PREFIX) :]
