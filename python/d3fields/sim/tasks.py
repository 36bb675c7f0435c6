"""The rearrangement tasks, modelled on the supplement's (Table 1): which objects, where they
start, where the goal puts them, with which skill. Seeds randomise the objects, the start and
the goal."""

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .world import CATALOG, wrap

# Success per object, the criterion benchmark suites of this kind use: within 2 cm and 15° (yaw,
# modulo the object's rotational symmetry) of its goal pose.
POSITION_TOLERANCE_M = 0.02
YAW_TOLERANCE_DEG = 15.0
# Objects start and end inside this square (metres from the table centre).
AREA = 0.2


@dataclass(frozen=True)
class Task:
    name: str
    description: str
    skill: str  # "pick-place" or "push"
    budget: int  # steps (actions) allowed per object

    def sample(self, seed):
        """(labels, start poses, goal poses), poses as (x, y, yaw)."""
        rng = np.random.default_rng(seed)
        return SAMPLERS[self.name](rng)


def scatter(rng, labels, keep=(), tries=2000):
    """Random poses for `labels` whose footprints do not overlap each other or `keep`."""
    poses = []
    for label in labels:
        r = CATALOG[label]["radius"]
        for _ in range(tries):
            x, y = rng.uniform(-AREA, AREA, 2)
            others = list(keep) + [(p, lab) for p, lab in zip(poses, labels)]
            if all(math.hypot(x - p[0], y - p[1]) > r + CATALOG[lab]["radius"] + 0.01 for p, lab in others):
                poses.append((float(x), float(y), float(rng.uniform(-math.pi, math.pi))))
                break
        else:
            raise RuntimeError("could not place every object without overlap")
    return poses


def mugs(rng):
    """Three mugs in a row, handles the same way; they start anywhere."""
    labels = ["mug"] * 3
    start = scatter(rng, labels)
    y0, x0 = rng.uniform(-0.12, 0.12), rng.uniform(-0.04, 0.04)
    yaw = float(rng.uniform(-math.pi, math.pi))
    goal = [(float(x0 + dx), float(y0), yaw) for dx in (-0.14, 0.0, 0.14)]
    return labels, start, goal


def tidy(rng):
    """Three of duck, teddy, cube, lego, shoe into a random goal layout."""
    labels = [str(x) for x in rng.choice(["duck", "teddy", "cube", "lego", "shoe"], size=3, replace=False)]
    start = scatter(rng, labels)
    goal = scatter(rng, labels)
    return labels, start, goal


def push(rng):
    """One shoe-sized box pushed 8-15 cm and turned up to 30° to a goal pose."""
    x, y = rng.uniform(-0.08, 0.08, 2)
    yaw = float(rng.uniform(-math.pi, math.pi))
    d, heading = rng.uniform(0.08, 0.15), rng.uniform(-math.pi, math.pi)
    turn = float(rng.uniform(-math.radians(30), math.radians(30)))
    return ["shoe"], [(float(x), float(y), yaw)], [(float(x + d * math.cos(heading)), float(y + d * math.sin(heading)), wrap(yaw + turn))]


SAMPLERS = {"mugs": mugs, "tidy": tidy, "push": push}
TASKS = {
    "mugs": Task("mugs", "organise mugs: three same-class mugs into a row, handles one way (pick-and-place)", "pick-place", 3),
    "tidy": Task("tidy", "tidy mixed objects into a goal layout (pick-and-place)", "pick-place", 3),
    "push": Task("push", "push a shoe-sized box to a goal pose (pushing)", "push", 12),
}


def yaw_error_deg(label, yaw, goal_yaw):
    """|yaw − goal yaw| in degrees, modulo the object's rotational symmetry."""
    sym = math.radians(CATALOG[label]["symmetry"])
    e = (yaw - goal_yaw) % sym
    return math.degrees(min(e, sym - e))


def judge(labels, poses, goals):
    """Per object {label, position_error_m, yaw_error_deg, success} against the goal poses:
    objects of one label are interchangeable (any mug may take any goal mug's place), so each
    label's objects take the assignment to its goal poses with the fewest failures, then the
    least error."""
    out = [None] * len(labels)
    for label in sorted(set(labels)):
        idx = [i for i, lab in enumerate(labels) if lab == label]
        best = None
        for perm in itertools.permutations(idx):
            errs = []
            for i, g in zip(idx, perm):
                pe = math.hypot(poses[i][0] - goals[g][0], poses[i][1] - goals[g][1])
                ye = yaw_error_deg(label, poses[i][2], goals[g][2])
                errs.append((pe, ye))
            fails = sum(pe > POSITION_TOLERANCE_M or ye > YAW_TOLERANCE_DEG for pe, ye in errs)
            key = (fails, sum(pe / POSITION_TOLERANCE_M + ye / YAW_TOLERANCE_DEG for pe, ye in errs))
            if best is None or key < best[0]:
                best = (key, errs)
        for i, (pe, ye) in zip(idx, best[1]):
            ok = pe <= POSITION_TOLERANCE_M and ye <= YAW_TOLERANCE_DEG
            out[i] = {"label": label, "position_error_m": round(pe, 4), "yaw_error_deg": round(ye, 2), "success": ok}
    return out
