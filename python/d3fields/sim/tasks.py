"""The rearrangement tasks, modelled on the supplement's (Table 1): which objects, where they
start, where the goal puts them, with which skill. Seeds randomise the objects, the start and
the goal."""

import itertools
import math
from dataclasses import dataclass

import numpy as np

from .categories import instances
from .world import label_of, radius_of, symmetry_of, wrap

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
    row: str = ""  # the supplement's Table 1 row it stands for, if any
    # The association's voxel (metres): None for the engine's 3 cm.
    association_voxel: float = None

    def sample(self, seed):
        """(objects, start poses, goal poses, goal objects), poses as (x, y, yaw); the goal image
        shows `goal objects` (the same names for this project's own tasks, other instances of
        the same categories for the Table 1 tasks) at the goal poses."""
        rng = np.random.default_rng(seed)
        s = SAMPLERS[self.name](rng)
        return s if len(s) == 4 else (*s, list(s[0]))


def scatter(rng, labels, keep=(), tries=2000):
    """Random poses for objects `labels` (names) whose footprints do not overlap each other or
    `keep`."""
    poses = []
    for label in labels:
        r = radius_of(label)
        for _ in range(tries):
            x, y = rng.uniform(-AREA, AREA, 2)
            others = list(keep) + [(p, lab) for p, lab in zip(poses, labels)]
            if all(math.hypot(x - p[0], y - p[1]) > r + radius_of(lab) + 0.01 for p, lab in others):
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


def push_poses(rng):
    """A start pose near the centre and a goal 8-15 cm away, turned up to 30°."""
    x, y = rng.uniform(-0.08, 0.08, 2)
    yaw = float(rng.uniform(-math.pi, math.pi))
    d, heading = rng.uniform(0.08, 0.15), rng.uniform(-math.pi, math.pi)
    turn = float(rng.uniform(-math.radians(30), math.radians(30)))
    return [(float(x), float(y), yaw)], [(float(x + d * math.cos(heading)), float(y + d * math.sin(heading)), wrap(yaw + turn))]


def push(rng):
    """One shoe-sized box pushed 8-15 cm and turned up to 30° to a goal pose."""
    return ["shoe"], *push_poses(rng)


# --- the supplement's Table 1 -------------------------------------------------------------
# Each row's objects are category instances (`categories.py`, three per category). The goal image
# shows other instances of the same categories in the goal layout: where a task uses fewer
# instances of a category than it has, the goal's are drawn from the others; where it uses all
# three (three mugs), the goal shows the same three in other places, since a category has no
# fourth.


def pick_instances(rng, categories):
    """Scene and goal instance names for `categories` (a category may repeat): the goal avoids
    the scene's instance of each slot's category wherever the category has one to spare."""
    picks = {}
    for cat in sorted(set(categories)):
        n = categories.count(cat)
        names = [i.name for i in instances(cat)]
        order = [names[k] for k in rng.permutation(len(names))]
        chosen, spare = order[:n], order[n:]
        # With no spare instance (all in the scene) the goal shows them, each in another slot.
        others = [spare[k % len(spare)] for k in range(n)] if spare else chosen[1:] + chosen[:1]
        picks[cat] = (iter(chosen), iter(others))
    return [next(picks[c][0]) for c in categories], [next(picks[c][1]) for c in categories]


def row_layout(rng, count, spacing, yaw_offset=0.0, offsets=None):
    """`count` goal poses in a row `spacing` apart (or at `offsets` along it), the row somewhere
    near the centre at a random heading, every object turned the same way (`yaw_offset` from the
    row's direction)."""
    heading = float(rng.uniform(-math.pi, math.pi))
    cx, cy = rng.uniform(-0.05, 0.05, 2)
    d = np.array([math.cos(heading), math.sin(heading)])
    if offsets is None:
        offsets = (np.arange(count) - (count - 1) / 2) * spacing
    return [(float(cx + o * d[0]), float(cy + o * d[1]), wrap(heading + yaw_offset)) for o in offsets]


def _layout_sampler(categories, layout):
    def sample(rng):
        names, goal_names = pick_instances(rng, categories)
        start = scatter(rng, names)
        return names, start, layout(rng, names), goal_names
    return sample


def serve_food(rng):
    """Three of cupcake, bread, tomato, lemon, banana served in a row."""
    cats = [str(c) for c in rng.choice(["cupcake", "bread", "tomato", "lemon", "banana"], size=3, replace=False)]
    return _layout_sampler(cats, lambda r, names: row_layout(r, 3, 0.13, math.pi / 2))(rng)


def push_shoe(rng):
    """One shoe pushed 8-15 cm and turned up to 30°."""
    names, goal_names = pick_instances(rng, ["shoe"])
    return names, *push_poses(rng), goal_names


SAMPLERS = {
    "mugs": mugs, "tidy": tidy, "push": push,
    "serve-food": serve_food,
    "organize-mugs": _layout_sampler(["mug"] * 3, lambda r, n: row_layout(r, 3, 0.15)),
    "organize-shoes": _layout_sampler(["shoe"] * 2, lambda r, n: row_layout(r, 2, 0.09, math.pi / 2)),
    "organize-utensils": _layout_sampler(["knife", "spoon", "fork"], lambda r, n: row_layout(r, 3, 0.05, math.pi / 2)),
    "organize-office": _layout_sampler(["mouse", "pen", "mug"], lambda r, n: row_layout(r, 3, 0.14, math.pi / 2)),
    # The utensils 5 cm apart, the bowl 13 cm beyond the fork.
    "organize-utensils-bowl": _layout_sampler(["knife", "spoon", "fork", "bowl"],
                                          lambda r, n: row_layout(r, 4, 0, math.pi / 2, offsets=[-0.1, -0.05, 0.0, 0.13])),
    "organize-fruits": _layout_sampler(["apple", "apple", "banana"], lambda r, n: row_layout(r, 3, 0.12, math.pi / 2)),
    "push-shoes": push_shoe,
}
# An instance needs 10 voxels of observed surface; a 5 cm tomato or cupcake shows about 6 at the
# engine's 3 cm (and was dropped, serve-food seed 7) and 40 at 1.5 cm, so the Table 1 tasks, whose
# smallest objects are that size, associate at 1.5 cm.
TABLE_ASSOCIATION_VOXEL = 0.015


def table_task(name, description, skill, budget, row):
    """A Table 1 task: its row, and the association voxel its small objects need."""
    return Task(name, description, skill, budget, row, association_voxel=TABLE_ASSOCIATION_VOXEL)


TASKS = {
    "mugs": Task("mugs", "organise mugs: three same-class mugs into a row, handles one way (pick-and-place)", "pick-place", 3),
    "tidy": Task("tidy", "tidy mixed objects into a goal layout (pick-and-place)", "pick-place", 3),
    "push": Task("push", "push a shoe-sized box to a goal pose (pushing)", "push", 12),
    # Table 1: simulation rows.
    "serve-food": table_task("serve-food", "three of cupcake, bread, tomato, lemon, banana served in a row (pick-and-place)",
                       "pick-place", 3, "Serve Food (sim)"),
    "organize-mugs": table_task("organize-mugs", "three mugs of different shapes and colours into a row, handles one way "
                          "(pick-and-place)", "pick-place", 3, "Organize Mugs (sim)"),
    "organize-shoes": table_task("organize-shoes", "two shoes side by side, toes one way (pick-and-place)", "pick-place", 3,
                           "Organize Shoes (sim, real)"),
    "organize-utensils": table_task("organize-utensils", "knife, spoon and fork parallel in a row (pick-and-place)",
                              "pick-place", 3, "Organize Utensils (sim)"),
    # Table 1: real-world rows, in simulation.
    "organize-office": table_task("organize-office", "mouse, pen and mug into a row (pick-and-place)", "pick-place", 3,
                            "Organize Office Table (real)"),
    "organize-utensils-bowl": table_task("organize-utensils-bowl", "knife, spoon, fork parallel and the bowl beside them "
                                   "(pick-and-place)", "pick-place", 3, "Organize Utensils (real, with a bowl)"),
    "organize-fruits": table_task("organize-fruits", "two apples and a banana into a row (pick-and-place)", "pick-place", 3,
                            "Organize Fruits (real)"),
    "push-shoes": table_task("push-shoes", "push a shoe to a goal pose (pushing)", "push", 12, "Push Shoes (real)"),
}
# The tasks `python -m d3fields.sim table` runs, in Table 1's order (Collect Debris, which needs
# pile dynamics, is the learned-dynamics issue's).
TABLE = ["serve-food", "organize-mugs", "organize-shoes", "organize-utensils", "organize-office",
         "organize-utensils-bowl", "organize-fruits", "push-shoes"]



def yaw_error_deg(label, yaw, goal_yaw):
    """|yaw − goal yaw| in degrees, modulo the object's rotational symmetry (`label`: its name)."""
    sym = math.radians(symmetry_of(label))
    e = (yaw - goal_yaw) % sym
    return math.degrees(min(e, sym - e))


def judge(labels, poses, goals):
    """Per object {label, position_error_m, yaw_error_deg, success} against the goal poses:
    objects of one label are interchangeable (any mug may take any goal mug's place), so each
    label's objects take the assignment to its goal poses with the fewest failures, then the
    least error."""
    out = [None] * len(labels)
    for label in sorted(set(map(label_of, labels))):
        idx = [i for i, lab in enumerate(labels) if label_of(lab) == label]
        best = None
        for perm in itertools.permutations(idx):
            errs = []
            for i, g in zip(idx, perm):
                pe = math.hypot(poses[i][0] - goals[g][0], poses[i][1] - goals[g][1])
                ye = yaw_error_deg(labels[i], poses[i][2], goals[g][2])
                errs.append((pe, ye))
            fails = sum(pe > POSITION_TOLERANCE_M or ye > YAW_TOLERANCE_DEG for pe, ye in errs)
            key = (fails, sum(pe / POSITION_TOLERANCE_M + ye / YAW_TOLERANCE_DEG for pe, ye in errs))
            if best is None or key < best[0]:
                best = (key, errs)
        for i, (pe, ye) in zip(idx, best[1]):
            ok = pe <= POSITION_TOLERANCE_M and ye <= YAW_TOLERANCE_DEG
            out[i] = {"label": label, "position_error_m": round(pe, 4), "yaw_error_deg": round(ye, 2), "success": ok}
    return out
