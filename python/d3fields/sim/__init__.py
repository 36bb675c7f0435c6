"""A simulated tabletop for closed-loop rearrangement (PyBullet, an optional extra:
`pip install ".[sim]"`): `World` (objects, cameras, skills), `TASKS`, and `run` / `Episode`,
the loop that perceives, tracks, plans and acts until the goal image is reached."""

from .loop import Episode, run
from .tasks import TASKS, judge
from .world import World

__all__ = ["Episode", "TASKS", "World", "judge", "run"]
