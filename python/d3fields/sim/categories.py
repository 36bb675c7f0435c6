"""Object categories with several instances each, for the supplement's task table (Table 1).

Every category is a template of primitive parts (boxes, spheres, capsules, cylinders) in its
own frame: x along the object's length, z up, the base on z = 0. An instance is the template
scaled anisotropically by its own `(sx, sy, sz)` with its own colour, so the three instances of
a category differ in size, proportions and colour, and the same part of each sits at the same
*canonical* coordinates (the instance's coordinates divided by its scale). Each category names
ten canonical keypoints (tip, handle end, heel, ...) for the correspondence score and its
rotational symmetry (degrees: 360 none, 180 two-fold, 1 continuous) for the pose score.

Nothing is downloaded: the shapes are built at run time from these numbers, visual and
collision alike (PyBullet's primitive shape arrays), so what the cameras see is what collides.
"""

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Part:
    """A primitive in the template frame: `kind` box (half extents), sphere (radius), capsule or
    cylinder (radius, length along its axis, x or z)."""

    kind: str
    centre: tuple
    size: tuple
    axis: str = "z"
    yaw: float = 0.0  # boxes: turned about z (radians)


@dataclass(frozen=True)
class Category:
    name: str
    parts: tuple
    keypoints: tuple  # ten (x, y, z) in the template frame, each on or near the surface
    keypoint_names: tuple
    symmetry: float
    mass: float
    instances: tuple  # ((sx, sy, sz), (r, g, b)) per instance


@dataclass(frozen=True)
class Instance:
    """One instance: its category, index, scale and colour; `name` is `category/k`."""

    category: Category
    index: int
    scale: tuple
    rgba: tuple
    name: str = field(init=False)

    def __post_init__(self):
        object.__setattr__(self, "name", f"{self.category.name}/{self.index}")

    @property
    def label(self):
        return self.category.name

    @property
    def symmetry(self):
        return self.category.symmetry

    @property
    def mass(self):
        return self.category.mass * float(np.prod(self.scale))

    def parts(self):
        """The parts scaled to this instance: (kind, centre, size, axis, yaw)."""
        s = np.asarray(self.scale, np.float64)
        out = []
        for p in self.category.parts:
            c = tuple(np.asarray(p.centre) * s)
            yaw = p.yaw
            if p.kind == "box":
                # A turned box keeps its shape: its own axes are stretched by the scale along them.
                cs, sn = np.cos(p.yaw), np.sin(p.yaw)
                fx, fy = np.hypot(s[0] * cs, s[1] * sn), np.hypot(s[0] * sn, s[1] * cs)
                size = (p.size[0] * fx, p.size[1] * fy, p.size[2] * s[2])
                yaw = float(np.arctan2(s[1] * sn, s[0] * cs))
            elif p.kind == "sphere":
                size = (p.size[0] * float(np.mean(s)),)
            else:  # capsule / cylinder: radius by the two cross axes, length by its own
                along = 0 if p.axis == "x" else 2
                cross = [s[i] for i in range(3) if i != along]
                size = (p.size[0] * float(np.mean(cross)), p.size[1] * s[along])
            out.append((p.kind, c, size, p.axis, yaw))
        return out

    def keypoints(self):
        """The ten keypoints (10, 3) in this instance's frame."""
        return np.asarray(self.category.keypoints, np.float64) * np.asarray(self.scale)

    def canonical(self, local):
        """Object-frame points (N, 3) in the category's canonical frame."""
        return np.asarray(local, np.float64) / np.asarray(self.scale)

    def radius(self):
        """Footprint radius (metres): the farthest part corner from the origin in the plane."""
        r = 0.0
        for kind, c, size, axis, _ in self.parts():
            if kind == "box":
                ext = np.hypot(c[0], c[1]) + np.hypot(size[0], size[1])
            elif kind == "sphere":
                ext = np.hypot(c[0], c[1]) + size[0]
            elif axis == "x":
                ext = np.hypot(abs(c[0]) + size[1] / 2 + size[0], abs(c[1]) + size[0])
            else:
                ext = np.hypot(c[0], c[1]) + size[0]
            r = max(r, float(ext))
        return r


def _ring(radius, wall, height, segments=12, z0=0.0):
    """A thin-walled ring of boxes, each turned to face the centre (a bowl's or a mug's wall)."""
    parts = []
    chord = 2 * radius * np.tan(np.pi / segments)
    for k in range(segments):
        a = 2 * np.pi * k / segments
        parts.append(Part("box", ((radius - wall / 2) * np.cos(a), (radius - wall / 2) * np.sin(a), z0 + height / 2),
                          (wall / 2, chord / 2 + 0.001, height / 2), yaw=float(a)))
    return parts


def _kp(*points):
    return tuple(tuple(float(v) for v in p) for p in points)


CATEGORIES = {}


def _add(c):
    assert len(c.keypoints) == 10 and len(c.keypoint_names) == 10, c.name
    CATEGORIES[c.name] = c


# Flat utensils, 17 cm long along x, the business end at +x.
_add(Category(
    "knife",
    (Part("box", (-0.045, 0, 0.006), (0.04, 0.009, 0.006)), Part("box", (0.045, 0, 0.003), (0.05, 0.011, 0.003))),
    _kp((0.095, 0, 0.006), (0.07, 0, 0.006), (0.045, 0, 0.006), (0.02, 0, 0.006), (0.0, 0.011, 0.003),
        (0.0, -0.011, 0.003), (-0.02, 0, 0.012), (-0.045, 0, 0.012), (-0.07, 0, 0.012), (-0.085, 0, 0.006)),
    ("tip", "blade front", "blade middle", "blade back", "bolster left", "bolster right", "handle front",
     "handle middle", "handle back", "handle end"),
    360, 0.08, (((1.0, 1.0, 1.0), (0.75, 0.75, 0.8)), ((1.15, 0.85, 1.1), (0.2, 0.2, 0.25)), ((0.9, 1.2, 1.0), (0.55, 0.35, 0.2)))))
_add(Category(
    "spoon",
    (Part("box", (-0.04, 0, 0.005), (0.05, 0.007, 0.005)), Part("cylinder", (0.045, 0, 0.006), (0.02, 0.012))),
    _kp((0.065, 0, 0.012), (0.045, 0.02, 0.012), (0.045, -0.02, 0.012), (0.045, 0, 0.012), (0.025, 0, 0.012),
        (0.005, 0, 0.01), (-0.02, 0, 0.01), (-0.045, 0, 0.01), (-0.07, 0, 0.01), (-0.09, 0, 0.005)),
    ("bowl tip", "bowl left", "bowl right", "bowl centre", "bowl back", "neck", "handle front", "handle middle",
     "handle back", "handle end"),
    360, 0.06, (((1.0, 1.0, 1.0), (0.8, 0.8, 0.85)), ((1.1, 1.2, 1.0), (0.85, 0.7, 0.3)), ((0.85, 0.9, 1.2), (0.3, 0.5, 0.8)))))
_add(Category(
    "fork",
    (Part("box", (-0.04, 0, 0.005), (0.05, 0.007, 0.005)), Part("box", (0.025, 0, 0.004), (0.015, 0.013, 0.004)),
     Part("box", (0.06, 0.009, 0.003), (0.02, 0.003, 0.003)), Part("box", (0.06, -0.009, 0.003), (0.02, 0.003, 0.003)),
     Part("box", (0.06, 0.0, 0.003), (0.02, 0.003, 0.003))),
    _kp((0.08, 0.009, 0.006), (0.08, 0, 0.006), (0.08, -0.009, 0.006), (0.045, 0, 0.006), (0.025, 0.013, 0.008),
        (0.025, -0.013, 0.008), (-0.02, 0, 0.01), (-0.045, 0, 0.01), (-0.07, 0, 0.01), (-0.09, 0, 0.005)),
    ("tine left", "tine middle", "tine right", "tine base", "head left", "head right", "handle front",
     "handle middle", "handle back", "handle end"),
    360, 0.06, (((1.0, 1.0, 1.0), (0.7, 0.72, 0.78)), ((1.15, 1.1, 1.0), (0.9, 0.3, 0.3)), ((0.9, 1.25, 1.1), (0.25, 0.6, 0.35)))))
_add(Category(
    "bowl",
    tuple(_ring(0.06, 0.008, 0.05, z0=0.006)) + (Part("cylinder", (0, 0, 0.003), (0.045, 0.006)),),
    _kp((0.06, 0, 0.056), (0, 0.06, 0.056), (-0.06, 0, 0.056), (0, -0.06, 0.056), (0.042, 0.042, 0.056),
        (-0.042, -0.042, 0.056), (0.062, 0, 0.03), (-0.062, 0, 0.03), (0, 0, 0.006), (0.03, 0, 0.006)),
    ("rim +x", "rim +y", "rim -x", "rim -y", "rim +x+y", "rim -x-y", "side +x", "side -x", "inside centre",
     "inside +x"),
    1, 0.2, (((1.0, 1.0, 1.0), (0.9, 0.9, 0.85)), ((1.2, 1.2, 0.8), (0.3, 0.45, 0.75)), ((0.85, 0.85, 1.3), (0.8, 0.45, 0.25)))))
_add(Category(
    "mug",
    tuple(_ring(0.04, 0.006, 0.09, z0=0.006)) + (Part("cylinder", (0, 0, 0.003), (0.035, 0.006)),
                                                  Part("box", (0, 0.052, 0.07), (0.005, 0.012, 0.005)),
                                                  Part("box", (0, 0.052, 0.03), (0.005, 0.012, 0.005)),
                                                  Part("box", (0, 0.062, 0.05), (0.005, 0.005, 0.025))),
    _kp((0.04, 0, 0.096), (-0.04, 0, 0.096), (0, -0.04, 0.096), (0, 0.04, 0.096), (0, 0.067, 0.05),
        (0, 0.06, 0.075), (0, 0.06, 0.025), (0.042, 0, 0.04), (-0.042, 0, 0.04), (0, -0.042, 0.04)),
    ("rim +x", "rim -x", "rim front", "rim handle side", "handle outside", "handle top", "handle bottom",
     "side +x", "side -x", "side front"),
    360, 0.3, (((1.0, 1.0, 1.0), (0.9, 0.2, 0.2)), ((1.2, 1.2, 0.85), (0.2, 0.6, 0.9)), ((0.85, 0.85, 1.2), (0.95, 0.85, 0.3)))))
# A shoe, 18 cm long, toe at +x.
_add(Category(
    "shoe",
    (Part("box", (0, 0, 0.008), (0.09, 0.035, 0.008)), Part("box", (-0.04, 0, 0.04), (0.05, 0.032, 0.025)),
     Part("capsule", (0.045, 0, 0.03), (0.025, 0.05), "x")),
    _kp((0.095, 0, 0.01), (0.07, 0.03, 0.02), (0.07, -0.03, 0.02), (0.045, 0, 0.055), (0, 0.035, 0.02),
        (0, -0.035, 0.02), (-0.04, 0, 0.066), (-0.09, 0, 0.04), (-0.09, 0.03, 0.01), (-0.09, -0.03, 0.01)),
    ("toe", "toe left", "toe right", "vamp", "waist left", "waist right", "collar", "heel", "heel left",
     "heel right"),
    360, 0.3, (((1.0, 1.0, 1.0), (0.25, 0.3, 0.7)), ((1.12, 0.9, 1.1), (0.75, 0.2, 0.2)), ((0.9, 1.1, 0.85), (0.85, 0.85, 0.85)))))
# Food.
_add(Category(
    "cupcake",
    (Part("cylinder", (0, 0, 0.017), (0.028, 0.034)), Part("sphere", (0, 0, 0.036), (0.03,))),
    _kp((0, 0, 0.066), (0.021, 0, 0.057), (-0.021, 0, 0.057), (0, 0.021, 0.057), (0, -0.021, 0.057),
        (0.028, 0, 0.012), (-0.028, 0, 0.012), (0, 0.028, 0.012), (0, -0.028, 0.012), (0.03, 0, 0.036)),
    ("top", "frosting +x", "frosting -x", "frosting +y", "frosting -y", "case +x", "case -x", "case +y", "case -y",
     "rim +x"),
    1, 0.06, (((1.0, 1.0, 1.0), (0.9, 0.55, 0.7)), ((1.2, 1.2, 0.9), (0.95, 0.9, 0.8)), ((0.85, 0.85, 1.15), (0.45, 0.3, 0.2)))))
_add(Category(
    "bread",
    (Part("box", (0, 0, 0.02), (0.07, 0.04, 0.02)), Part("capsule", (0, 0, 0.04), (0.035, 0.1), "x")),
    _kp((0.085, 0, 0.04), (-0.085, 0, 0.04), (0, 0, 0.075), (0.04, 0, 0.072), (-0.04, 0, 0.072), (0, 0.04, 0.02),
        (0, -0.04, 0.02), (0.07, 0.04, 0.02), (-0.07, -0.04, 0.02), (0.07, -0.04, 0.02)),
    ("front", "back", "crown", "crown front", "crown back", "side left", "side right", "corner front left",
     "corner back right", "corner front right"),
    180, 0.15, (((1.0, 1.0, 1.0), (0.8, 0.55, 0.3)), ((1.2, 0.9, 0.85), (0.9, 0.75, 0.5)), ((0.85, 1.1, 1.15), (0.55, 0.35, 0.2)))))
_add(Category(
    "tomato",
    (Part("sphere", (0, 0, 0.032), (0.032,)), Part("cylinder", (0, 0, 0.066), (0.004, 0.008))),
    _kp((0, 0, 0.07), (0.032, 0, 0.032), (-0.032, 0, 0.032), (0, 0.032, 0.032), (0, -0.032, 0.032),
        (0.023, 0.0, 0.055), (-0.023, 0, 0.055), (0.023, 0, 0.009), (-0.023, 0, 0.009), (0, 0.023, 0.055)),
    ("stem", "equator +x", "equator -x", "equator +y", "equator -y", "shoulder +x", "shoulder -x", "bottom +x",
     "bottom -x", "shoulder +y"),
    1, 0.12, (((1.0, 1.0, 1.0), (0.85, 0.12, 0.1)), ((1.25, 1.25, 1.1), (0.9, 0.35, 0.1)), ((0.8, 0.8, 0.8), (0.95, 0.8, 0.15)))))
_add(Category(
    "lemon",
    (Part("capsule", (0, 0, 0.026), (0.026, 0.03), "x"), Part("sphere", (0.043, 0, 0.026), (0.007,)),
     Part("sphere", (-0.043, 0, 0.026), (0.007,))),
    _kp((0.05, 0, 0.026), (-0.05, 0, 0.026), (0, 0, 0.052), (0.015, 0, 0.05), (-0.015, 0, 0.05), (0, 0.026, 0.026),
        (0, -0.026, 0.026), (0.03, 0.02, 0.03), (-0.03, -0.02, 0.03), (0.03, -0.02, 0.03)),
    ("tip", "stem end", "top", "top front", "top back", "side left", "side right", "front left", "back right",
     "front right"),
    180, 0.1, (((1.0, 1.0, 1.0), (0.95, 0.88, 0.2)), ((1.2, 1.05, 1.05), (0.75, 0.9, 0.2)), ((0.85, 0.9, 0.9), (0.98, 0.75, 0.15)))))
_add(Category(
    "banana",
    (Part("capsule", (-0.05, 0.015, 0.016), (0.016, 0.05), "x"), Part("capsule", (0.0, 0.0, 0.017), (0.017, 0.05), "x"),
     Part("capsule", (0.05, 0.015, 0.016), (0.016, 0.05), "x"), Part("cylinder", (0.1, 0.02, 0.01), (0.005, 0.02))),
    _kp((0.1, 0.02, 0.02), (0.075, 0.015, 0.03), (0.05, 0.015, 0.032), (0.025, 0.008, 0.033), (0, 0, 0.034),
        (-0.025, 0.008, 0.033), (-0.05, 0.015, 0.032), (-0.075, 0.015, 0.03), (-0.09, 0.015, 0.016), (0, -0.017, 0.017)),
    ("stem", "neck", "upper", "upper middle", "middle", "lower middle", "lower", "tail", "tip", "inner curve"),
    360, 0.12, (((1.0, 1.0, 1.0), (0.95, 0.85, 0.2)), ((1.15, 1.1, 1.1), (0.7, 0.8, 0.2)), ((0.85, 0.9, 0.9), (0.9, 0.75, 0.3)))))
_add(Category(
    "apple",
    (Part("sphere", (0, 0, 0.036), (0.036,)), Part("cylinder", (0, 0, 0.075), (0.003, 0.014))),
    _kp((0, 0, 0.082), (0.036, 0, 0.036), (-0.036, 0, 0.036), (0, 0.036, 0.036), (0, -0.036, 0.036),
        (0.025, 0, 0.062), (-0.025, 0, 0.062), (0.025, 0, 0.01), (-0.025, 0, 0.01), (0, 0.025, 0.062)),
    ("stem", "equator +x", "equator -x", "equator +y", "equator -y", "shoulder +x", "shoulder -x", "bottom +x",
     "bottom -x", "shoulder +y"),
    1, 0.15, (((1.0, 1.0, 1.0), (0.8, 0.1, 0.12)), ((1.15, 1.15, 1.05), (0.5, 0.8, 0.2)), ((0.9, 0.9, 0.95), (0.95, 0.75, 0.2)))))
# The office.
_add(Category(
    "mouse",
    (Part("box", (0, 0, 0.01), (0.05, 0.03, 0.01)), Part("capsule", (0, 0, 0.02), (0.022, 0.055), "x")),
    _kp((0.05, 0, 0.015), (-0.05, 0, 0.015), (0, 0, 0.042), (0.03, 0.012, 0.035), (0.03, -0.012, 0.035),
        (-0.03, 0, 0.035), (0, 0.03, 0.01), (0, -0.03, 0.01), (0.05, 0.03, 0.01), (-0.05, -0.03, 0.01)),
    ("front", "back", "hump", "left button", "right button", "palm rest", "left side", "right side",
     "front left corner", "back right corner"),
    360, 0.1, (((1.0, 1.0, 1.0), (0.15, 0.15, 0.17)), ((1.1, 1.15, 1.2), (0.9, 0.9, 0.92)), ((0.9, 0.9, 0.85), (0.3, 0.35, 0.6)))))
_add(Category(
    "pen",
    (Part("capsule", (0, 0, 0.007), (0.007, 0.12), "x"), Part("box", (-0.045, 0.009, 0.009), (0.02, 0.002, 0.003))),
    _kp((0.067, 0, 0.007), (0.05, 0, 0.012), (0.03, 0, 0.014), (0.01, 0, 0.014), (-0.01, 0, 0.014),
        (-0.03, 0, 0.014), (-0.045, 0.011, 0.009), (-0.06, 0, 0.012), (-0.067, 0, 0.007), (0.0, -0.007, 0.007)),
    ("tip", "grip", "barrel front", "barrel middle", "barrel", "barrel back", "clip", "cap", "cap end", "side"),
    360, 0.02, (((1.0, 1.0, 1.0), (0.1, 0.2, 0.7)), ((1.15, 1.2, 1.2), (0.85, 0.1, 0.1)), ((0.85, 0.9, 0.9), (0.1, 0.1, 0.1)))))


def instances(category):
    """The instances of a category, in order."""
    c = CATEGORIES[category]
    return [Instance(c, k, tuple(map(float, s)), (*map(float, rgb), 1.0)) for k, (s, rgb) in enumerate(c.instances)]


def instance(name):
    """An instance by its name (`category/k`)."""
    category, _, k = name.partition("/")
    if category not in CATEGORIES or not k.isdigit() or int(k) >= len(CATEGORIES[category].instances):
        raise KeyError(f"no object instance '{name}' (categories: {', '.join(sorted(CATEGORIES))}, 3 instances each)")
    return instances(category)[int(k)]
