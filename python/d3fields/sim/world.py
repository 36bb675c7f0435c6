"""A simulated tabletop on PyBullet: objects, fixed RGB-D cameras, a top-down reference camera,
stand-in descriptors, and the robot's two skills (pick-and-place, pushing).

Everything the engine sees comes from rendered images (colour, noisy depth, segmentation turned
into per-view detections, descriptor maps); the true poses are kept only to judge success.
"""

import math

import numpy as np
import pybullet as pb
import pybullet_data

import d3fields

from . import categories

# Physics rate (PyBullet's default) and how long an object is left to settle after a place.
HZ = 240
SETTLE_S = 0.6
# Image size and focal length of every camera (about a 70° horizontal field of view).
IMAGE = (320, 240)
FOCAL = 0.73 * IMAGE[0]
# Descriptor map cells: 4 × 4 pixels each, as a ViT's patch tokens pool their patch.
PATCH = 4
NEAR, FAR = 0.05, 3.0
# Depth noise (the usual structured-light model: σ grows with the square of the distance) and
# the fraction of pixels that return no reading; readings are quantised to millimetres.
DEPTH_SIGMA = (0.0012, 0.0019)
DROPOUT = 0.01
# Where the robot may put things (the planner's workspace) and where objects start.
WORKSPACE = ((-0.32, -0.32, -0.02), (0.32, 0.32, 0.25))
TABLE_HALF = 0.45
# The flat pusher (`World.push`): 1 cm thick along the push, 6 cm tall, driven 4 mm above the
# table.
PUSHER_HALF_THICKNESS, PUSHER_HALF_HEIGHT, PUSHER_CLEARANCE = 0.005, 0.03, 0.004


def look_at(eye, target, up):
    """OpenCV world -> camera (x right, y down, z forward) looking from `eye` at `target`."""
    eye, target, up = (np.asarray(v, np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, :3] = np.stack([x, y, z])
    m[:3, 3] = -m[:3, :3] @ eye
    return m


class Camera:
    """A pinhole camera: intrinsics [fx, fy, cx, cy] (pixel centres at integer coordinates) and
    an OpenCV world -> camera matrix; renders through PyBullet's CPU renderer."""

    def __init__(self, world_to_camera, size=IMAGE, focal=FOCAL):
        self.w, self.h = size
        self.K = [focal, focal, self.w / 2 - 0.5, self.h / 2 - 0.5]
        self.world_to_camera = world_to_camera
        gl = np.diag([1.0, -1.0, -1.0, 1.0]) @ world_to_camera  # OpenGL looks down -z, y up
        self.view = gl.T.reshape(-1).tolist()
        fov = math.degrees(2 * math.atan(self.h / (2 * focal)))
        self.proj = pb.computeProjectionMatrixFOV(fov, self.w / self.h, NEAR, FAR)

    def render(self, client):
        """(rgb (H, W, 3) uint8, depth (H, W) metres, segmentation (H, W) body ids or -1)."""
        _, _, rgb, depth, seg = pb.getCameraImage(
            self.w, self.h, self.view, self.proj, renderer=pb.ER_TINY_RENDERER, physicsClientId=client
        )
        rgb = np.ascontiguousarray(np.asarray(rgb, np.uint8).reshape(self.h, self.w, 4)[:, :, :3])
        d = np.asarray(depth, np.float64).reshape(self.h, self.w)
        z = FAR * NEAR / (FAR - (FAR - NEAR) * d)
        seg = np.asarray(seg, np.int64).reshape(self.h, self.w)
        z[seg < 0] = 0.0  # nothing hit
        return rgb, z.astype(np.float32), seg

    def back_project(self, depth):
        """World points (H, W, 3) of a depth image."""
        fx, fy, cx, cy = self.K
        v, u = np.mgrid[0 : self.h, 0 : self.w].astype(np.float64)
        pc = np.stack([(u - cx) / fx * depth, (v - cy) / fy * depth, depth], -1)
        r, t = self.world_to_camera[:3, :3], self.world_to_camera[:3, 3]
        return (pc - t) @ r  # R^T (p - t)

    def project(self, points):
        """Pixels (N, 2) of world points and whether each is in front of the camera."""
        uv, z = self.project_depth(points)
        return uv, z > 1e-6

    def project_depth(self, points):
        """Pixels (N, 2) of world points and their camera depths (N,) (pixels of points not in
        front of the camera are meaningless)."""
        pc = points @ self.world_to_camera[:3, :3].T + self.world_to_camera[:3, 3]
        fx, fy, cx, cy = self.K
        z = pc[:, 2]
        zs = np.where(z > 1e-6, z, 1.0)
        return np.stack([fx * pc[:, 0] / zs + cx, fy * pc[:, 1] / zs + cy], -1), z


def ring_cameras(n=4, radius=0.55, height=0.5):
    """`n` cameras on a ring around the table, looking at its centre."""
    cams = []
    for i in range(n):
        az = 2 * math.pi * (i + 0.125) / n
        eye = (radius * math.cos(az), radius * math.sin(az), height)
        cams.append(Camera(look_at(eye, (0, 0, 0.03), (0, 0, 1))))
    return cams


# The reference camera: top-down, 0.75 m above the table, at twice the ring cameras'
# resolution (1 cm on the table is about 6 pixels), so that goal pixels pin poses to well under
# the 2 cm the tasks ask for.
REFERENCE_IMAGE = (640, 480)


def reference_camera():
    """The top-down reference camera the goal image is taken from."""
    return Camera(look_at((0, 0, 0.75), (0, 0, 0), (0, 1, 0)), REFERENCE_IMAGE, 0.73 * REFERENCE_IMAGE[0])


# The objects: PyBullet's bundled models, plus box-shaped ones built here. `symmetry` is the
# smallest rotation about the vertical that maps the object onto itself (degrees; 360 = none),
# used only to judge yaw errors.
CATALOG = {
    "mug": {"mug": True, "symmetry": 360, "radius": 0.065},
    "duck": {"urdf": "duck_vhacd.urdf", "symmetry": 360, "radius": 0.065},
    "teddy": {"urdf": "teddy_vhacd.urdf", "symmetry": 360, "radius": 0.06},
    "lego": {"urdf": "lego/lego.urdf", "scale": 1.6, "symmetry": 90, "radius": 0.04},
    "cube": {"urdf": "cube_small.urdf", "symmetry": 90, "radius": 0.04},
    "shoe": {"box": (0.07, 0.03, 0.025), "mass": 0.3, "rgba": (0.25, 0.3, 0.7, 1), "symmetry": 180, "radius": 0.08},
}


def instance_of(name):
    """The category instance an object name (`category/k`) stands for, else None (a CATALOG
    object)."""
    return categories.instance(name) if "/" in name else None


def label_of(name):
    """The label detectors report for an object: its category (`mug` for `mug/2`)."""
    return name.partition("/")[0]


def symmetry_of(name):
    """An object's rotational symmetry about z, degrees (360: none)."""
    inst = instance_of(name)
    return inst.symmetry if inst is not None else CATALOG[name]["symmetry"]


def radius_of(name):
    """An object's footprint radius (metres), for placing objects apart."""
    inst = instance_of(name)
    return inst.radius() if inst is not None else CATALOG[name]["radius"]


# The mug's collision shape (metres, kilograms): the bundled mesh's 4.4 cm radius, 10 cm height.
MUG_RADIUS, MUG_WALL, MUG_HEIGHT, MUG_MASS = 0.044, 0.006, 0.1, 0.35


def yaw_of(quaternion):
    x, y, z, w = quaternion
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def wrap(angle):
    return (angle + math.pi) % (2 * math.pi) - math.pi


def pose_matrix(position, quaternion):
    m = np.eye(4)
    m[:3, :3] = np.asarray(pb.getMatrixFromQuaternion(quaternion)).reshape(3, 3)
    m[:3, 3] = position
    return m


class Descriptors:
    """Stand-in descriptors that behave like DINOv2 patch tokens: per channel a class embedding
    plus smooth functions of the surface point in its object's own frame (`sin(k·x + φ)`, wave
    numbers 10-80 rad/m), averaged over the 2 × 2 samples of each map cell's patch, plus noise.
    Parts of same-class objects therefore correspond, and descriptors move with their object;
    the table's use world coordinates. The same recipe as the bundled scene's
    (`d3fields::synthetic::tabletop`). A real feature model plugs in through `World(features=)`:
    a callable (rgb (H, W, 3) uint8) -> (h, w, C) float32."""

    CLASS_WEIGHT, WAVE_WEIGHT, NOISE = 0.6, 0.08, 0.01

    def __init__(self, labels, channels=64, seed=0):
        rng = np.random.default_rng(seed)
        self.channels = channels
        self.classes = {}
        for label in ["table", *sorted(set(labels))]:
            e = rng.normal(size=channels)
            self.classes[label] = e / np.linalg.norm(e) * math.sqrt(channels) * 0.05
        d = rng.normal(size=(channels, 3))
        self.waves = d / np.linalg.norm(d, axis=1, keepdims=True) * rng.uniform(10, 80, size=(channels, 1))
        self.phases = rng.uniform(0, 2 * math.pi, size=channels)
        self.rng = np.random.default_rng(seed + 1)

    def of(self, local, labels):
        """Descriptors (S, C) of surface points at canonical object-frame coordinates `local`
        (S, 3): an instance's own coordinates divided by its scale, so the same part of two
        instances of a category gets the same descriptor, as DINOv2's do."""
        e = np.stack([self.classes[label] for label in labels]) if len(labels) else np.zeros((0, self.channels))
        return self.CLASS_WEIGHT * e + self.WAVE_WEIGHT * np.sin(local @ self.waves.T + self.phases)

    def map(self, camera, depth, seg, bodies):
        """The descriptor map (H/PATCH, W/PATCH, C) of a rendered view; `bodies` maps body id ->
        (label, world -> canonical object frame 4×4)."""
        h, w = depth.shape
        mh, mw = h // PATCH, w // PATCH
        world = camera.back_project(depth.astype(np.float64))
        acc = np.zeros((mh, mw, self.channels))
        hits = np.zeros((mh, mw, 1))
        cy, cx = np.mgrid[0:mh, 0:mw]
        for sy in (PATCH // 4, 3 * PATCH // 4):
            for sx in (PATCH // 4, 3 * PATCH // 4):
                py, px = cy * PATCH + sy, cx * PATCH + sx
                s = seg[py, px].reshape(-1)
                p = world[py, px].reshape(-1, 3)
                seen = depth[py, px].reshape(-1) > 0
                local = p.copy()
                labels = ["table"] * len(s)
                for body, (label, to_local) in bodies.items():
                    sel = s == body
                    if sel.any():
                        local[sel] = p[sel] @ to_local[:3, :3].T + to_local[:3, 3]
                        for i in np.flatnonzero(sel):
                            labels[i] = label
                f = self.of(local, labels) * seen[:, None]
                acc += f.reshape(mh, mw, -1)
                hits += seen.reshape(mh, mw, 1)
        out = acc / np.maximum(hits, 1) + self.rng.normal(0, self.NOISE, size=acc.shape)
        return out.astype(np.float32)


class World:
    """A PyBullet tabletop with objects, 4 RGB-D cameras and a top-down reference camera.

    `objects`: labels (keys of CATALOG); `poses`: (x, y, yaw) each. `miss` and `false` are the
    per-view probabilities that a detector misses an object or reports a false one."""

    def __init__(self, objects, poses, seed=0, channels=64, miss=0.0, false=0.0, features=None, maps=True):
        self.client = pb.connect(pb.DIRECT)
        c = self.client
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        pb.setGravity(0, 0, -9.81, physicsClientId=c)
        pb.setTimeStep(1 / HZ, physicsClientId=c)
        self.rng = np.random.default_rng(seed)
        self.miss, self.false = miss, false
        table = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[TABLE_HALF, TABLE_HALF, 0.01], physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[TABLE_HALF, TABLE_HALF, 0.01],
                                   rgbaColor=[0.82, 0.74, 0.62, 1], physicsClientId=c)
        self.table = pb.createMultiBody(0, table, vis, [0, 0, -0.01], physicsClientId=c)
        pb.changeDynamics(self.table, -1, lateralFriction=0.5, physicsClientId=c)
        # `names` are what is on the table (CATALOG keys or category instances `category/k`),
        # `labels` what a detector calls them (the category).
        self.names = list(objects)
        self.labels = [label_of(n) for n in self.names]
        self.bodies = [self._load(name, pose) for name, pose in zip(self.names, poses)]
        self.cameras = ring_cameras()
        self.reference = reference_camera()
        self.descriptors = Descriptors(self.labels, channels, seed=1000 + seed)
        self.features = features
        # maps=False: observed frames carry no descriptor maps (a session that computes them on
        # its engine, `Rearranger(features=model)`, keeps them on the device); the goal image's
        # map is still computed, by `features` or the stand-in.
        self.maps = maps
        self.settle()

    # --- the world -----------------------------------------------------------------------
    def _load(self, name, pose):
        c = self.client
        orn = pb.getQuaternionFromEuler([0, 0, pose[2]])
        inst = instance_of(name)
        if inst is not None:
            body = self._instance(inst, pose)
            pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=c)
            return body
        spec = CATALOG[name]
        if "mug" in spec:
            body = self._mug(pose)
        elif "box" in spec:
            half = spec["box"]
            col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
            vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=spec["rgba"], physicsClientId=c)
            body = pb.createMultiBody(spec["mass"], col, vis, [pose[0], pose[1], half[2] + 0.001], orn,
                                      physicsClientId=c)
        else:
            body = pb.loadURDF(spec["urdf"], [pose[0], pose[1], 0.05], orn, globalScaling=spec.get("scale", 1.0),
                               physicsClientId=c)
            self._rest_on_table(body, pose)
        pb.changeDynamics(body, -1, lateralFriction=0.6, physicsClientId=c)
        return body

    def _mug(self, pose):
        """PyBullet's bundled mug (its visual mesh) with a hollow collision shape that matches
        it: 16 wall segments, a base and the handle. The bundled URDF collides as a solid
        cylinder, so fingers could not enter the cup the cameras see as open."""
        c = self.client
        r, wall, height, segments = MUG_RADIUS, MUG_WALL, MUG_HEIGHT, 16
        halves, positions, orientations = [], [], []
        chord = 2 * r * math.tan(math.pi / segments)
        for k in range(segments):
            a = 2 * math.pi * k / segments
            halves.append([wall / 2, chord / 2 + 0.001, height / 2])
            positions.append([(r - wall / 2) * math.cos(a), (r - wall / 2) * math.sin(a), height / 2])
            orientations.append(pb.getQuaternionFromEuler([0, 0, a]))
        halves.append([r * 0.7, r * 0.7, wall / 2])
        positions.append([0, 0, wall / 2])
        orientations.append([0, 0, 0, 1])
        # The handle: a loop on +y from 2.5 to 9 cm up, 4 cm out.
        for half, pos in [([0.006, 0.018, 0.005], [0, r + 0.016, 0.085]), ([0.006, 0.018, 0.005], [0, r + 0.016, 0.025]),
                          ([0.006, 0.005, 0.035], [0, r + 0.034, 0.055])]:
            halves.append(half)
            positions.append(pos)
            orientations.append([0, 0, 0, 1])
        col = pb.createCollisionShapeArray([pb.GEOM_BOX] * len(halves), halfExtents=halves,
                                           collisionFramePositions=positions,
                                           collisionFrameOrientations=orientations, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_MESH, fileName="objects/mug.obj", rgbaColor=[1, 0.2, 0.2, 1],
                                   visualFramePosition=[0, 0, 0.003], physicsClientId=c)
        orn = pb.getQuaternionFromEuler([0, 0, pose[2]])
        return pb.createMultiBody(MUG_MASS, col, vis, [pose[0], pose[1], 0.001], orn,
                                  baseInertialFramePosition=[0, 0, 0.04], physicsClientId=c)

    def _instance(self, inst, pose):
        """A category instance from its primitive parts, visual and collision alike."""
        c = self.client
        kinds = {"box": pb.GEOM_BOX, "sphere": pb.GEOM_SPHERE, "capsule": pb.GEOM_CAPSULE, "cylinder": pb.GEOM_CYLINDER}
        types, radii, halves, lengths, positions, orientations = [], [], [], [], [], []
        for kind, centre, size, axis, yaw in inst.parts():
            types.append(kinds[kind])
            radii.append(size[0] if kind != "box" else 0.0)
            halves.append(list(size) if kind == "box" else [0.0, 0.0, 0.0])
            lengths.append(size[1] if kind in ("capsule", "cylinder") else 0.0)
            positions.append(list(centre))
            orientations.append(pb.getQuaternionFromEuler([0, math.pi / 2 if axis == "x" else 0.0, yaw]))
        col = pb.createCollisionShapeArray(types, radii=radii, halfExtents=halves, lengths=lengths,
                                           collisionFramePositions=positions,
                                           collisionFrameOrientations=orientations, physicsClientId=c)
        vis = pb.createVisualShapeArray(types, radii=radii, halfExtents=halves, lengths=lengths,
                                        visualFramePositions=positions, visualFrameOrientations=orientations,
                                        physicsClientId=c)
        orn = pb.getQuaternionFromEuler([0, 0, pose[2]])
        body = pb.createMultiBody(inst.mass, col, vis, [pose[0], pose[1], 0.001], orn, physicsClientId=c)
        pb.changeVisualShape(body, -1, rgbaColor=list(inst.rgba), physicsClientId=c)
        return body

    def height(self, body):
        """Height of a body's base (metres)."""
        return pb.getBasePositionAndOrientation(body, physicsClientId=self.client)[0][2]

    def _rest_on_table(self, body, pose):
        """Puts `body` at (x, y, yaw) with its lowest point 1 mm above the table."""
        c = self.client
        orn = pb.getQuaternionFromEuler([0, 0, pose[2]])
        pb.resetBasePositionAndOrientation(body, [pose[0], pose[1], 0.2], orn, physicsClientId=c)
        lo, _ = pb.getAABB(body, physicsClientId=c)
        pb.resetBasePositionAndOrientation(body, [pose[0], pose[1], 0.2 - lo[2] + 0.001], orn, physicsClientId=c)
        pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)

    def settle(self, seconds=SETTLE_S):
        for _ in range(int(seconds * HZ)):
            pb.stepSimulation(physicsClientId=self.client)

    def close(self):
        pb.disconnect(self.client)

    def pose(self, i):
        """True planar pose (x, y, yaw) of object i."""
        pos, orn = pb.getBasePositionAndOrientation(self.bodies[i], physicsClientId=self.client)
        return (pos[0], pos[1], yaw_of(orn))

    def set_poses(self, poses):
        for body, pose in zip(self.bodies, poses):
            self._rest_on_table(body, pose)
        self.settle()

    # --- seeing ---------------------------------------------------------------------------
    def _bodies(self):
        """Body id -> (label, world -> canonical object frame 4×4)."""
        out = {}
        for body, name, label in zip(self.bodies, self.names, self.labels):
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
            to_local = np.linalg.inv(pose_matrix(pos, orn))
            inst = instance_of(name)
            if inst is not None:
                to_local = np.diag([*(1.0 / np.asarray(inst.scale)), 1.0]) @ to_local
            out[body] = (label, to_local)
        return out

    def keypoints(self, i):
        """The ten labelled keypoints (10, 3) of object i (a category instance) in the world."""
        inst = instance_of(self.names[i])
        if inst is None:
            raise ValueError(f"{self.names[i]} has no labelled keypoints (only category instances do)")
        pos, orn = pb.getBasePositionAndOrientation(self.bodies[i], physicsClientId=self.client)
        m = pose_matrix(pos, orn)
        return inst.keypoints() @ m[:3, :3].T + m[:3, 3]

    def _features(self, cam, rgb, depth, seg, bodies):
        if self.features is not None:
            return np.asarray(self.features(rgb), np.float32)
        return self.descriptors.map(cam, depth, seg, bodies)

    def _noisy(self, z):
        sigma = DEPTH_SIGMA[0] + DEPTH_SIGMA[1] * (z - 0.4) ** 2
        d = z + self.rng.normal(size=z.shape) * sigma
        d[self.rng.random(z.shape) < DROPOUT] = 0
        gy, gx = np.gradient(z)
        d[(np.hypot(gx, gy) > 0.02) & (self.rng.random(z.shape) < 0.5)] = 0  # edges drop out
        d[z <= 0] = 0
        return (np.round(d * 1000) / 1000).astype(np.float32)

    def _detections(self, seg):
        """Per-view detector output: masks with arbitrary per-view ids, a label and a confidence
        per instance; a missed object leaves no mask, a false one is a blob on the table."""
        ids = self.rng.permutation(len(self.bodies)) + 1
        masks = np.zeros(seg.shape, np.uint8)
        instances = []
        for i, (body, label) in enumerate(zip(self.bodies, self.labels)):
            sel = seg == body
            if sel.sum() < 20 or self.rng.random() < self.miss:
                continue
            masks[sel] = ids[i]
            instances.append({"id": int(ids[i]), "label": label, "confidence": float(self.rng.uniform(0.8, 1.0))})
        if self.rng.random() < self.false:
            h, w = seg.shape
            v, u = self.rng.integers(0, h), self.rng.integers(0, w)
            yy, xx = np.mgrid[0:h, 0:w]
            blob = ((yy - v) ** 2 + (xx - u) ** 2 < 36) & (seg == self.table)
            if blob.any():
                fid = len(self.bodies) + 1
                masks[blob] = fid
                instances.append({"id": fid, "label": str(self.rng.choice(self.labels)), "confidence": 0.5})
        return masks, instances

    def observe(self):
        """Renders every camera: (a d3fields.Frame, the colour images)."""
        bodies = self._bodies()
        views, images = [], []
        for cam in self.cameras:
            rgb, z, seg = cam.render(self.client)
            masks, instances = self._detections(seg)
            view = {"depth": self._noisy(z), "K": cam.K, "world_to_camera": cam.world_to_camera, "color": rgb,
                    "masks": masks, "instances": instances}
            if self.maps:
                view["features"] = self._features(cam, rgb, z, seg, bodies)
            views.append(view)
            images.append(rgb)
        self.last_views = views  # the arrays of the last observation (the correspondence score reads them)
        return d3fields.Frame.from_arrays(views), images

    def render_reference(self):
        rgb, _, _ = self.reference.render(self.client)
        return rgb

    def reference_masks(self):
        """What the reference camera sees of each label now: {label: (H, W) bool}."""
        _, _, seg = self.reference.render(self.client)
        return self._label_masks(seg)

    def _label_masks(self, seg):
        """{label: (H, W) bool} of a segmentation image: the pixels of the label's objects."""
        out = {}
        for body, label in zip(self.bodies, self.labels):
            out[label] = out.get(label, np.zeros(seg.shape, bool)) | (seg == body)
        return out

    def goal(self, poses):
        """The goal image of the arrangement `poses`, as the reference camera sees it (the
        objects are put there, rendered, and put back): a d3fields.Goal and its colour image."""
        view = self.goal_view(poses)
        return view["goal"], view["rgb"]

    def goal_view(self, poses):
        """`goal()` with what scoring needs of it: {"goal", "rgb", "depth" (H, W) metres,
        "features" (its descriptor map), "masks" {label: (H, W) bool}, "keypoints" (per object
        its ten labelled points (10, 3), None for objects without), "labels" (per object)}."""
        saved = [pb.getBasePositionAndOrientation(b, physicsClientId=self.client) for b in self.bodies]
        self.set_poses(poses)
        bodies = self._bodies()
        cam = self.reference
        rgb, z, seg = cam.render(self.client)
        masks = np.zeros(seg.shape, np.uint8)
        instances = []
        for i, (body, label) in enumerate(zip(self.bodies, self.labels)):
            masks[seg == body] = i + 1
            instances.append({"id": i + 1, "label": label, "confidence": 1.0})
        by_label = self._label_masks(seg)
        features = self._features(cam, rgb, z, seg, bodies)
        goal = d3fields.Goal.from_arrays(rgb, features, cam.K, cam.world_to_camera, masks=masks, instances=instances)
        keypoints = [self.keypoints(i) if instance_of(n) is not None else None for i, n in enumerate(self.names)]
        for body, (pos, orn) in zip(self.bodies, saved):
            pb.resetBasePositionAndOrientation(body, pos, orn, physicsClientId=self.client)
            pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        return {"goal": goal, "rgb": rgb, "depth": z, "features": features, "masks": by_label, "keypoints": keypoints,
                "labels": list(self.labels)}

    # --- acting ---------------------------------------------------------------------------
    def pick_place(self, i, transform, release=0.01):
        """Executes a planned object transform (4×4 world, current -> planned pose) as the
        planner's dynamics assume: the object follows the end-effector rigidly (it is carried,
        not dragged, so nothing is in its way), is released `release` m above where the
        transform puts it, and physics lets it settle."""
        body = self.bodies[i]
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self.client)
        m = np.asarray(transform, np.float64) @ pose_matrix(pos, orn)
        yaw = math.atan2(m[1, 0], m[0, 0])
        # The planner moves the object in SE(2): keep its tilt, turn it by the planned yaw.
        turned = pb.multiplyTransforms([0, 0, 0], pb.getQuaternionFromEuler([0, 0, yaw - yaw_of(orn)]), [0, 0, 0], orn)[1]
        pb.resetBasePositionAndOrientation(body, [m[0, 3], m[1, 3], pos[2] + release], turned,
                                           physicsClientId=self.client)
        pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self.settle()

    def lowered_onto(self, start, end, half_width=0.015):
        """The objects (indices) the pusher of `push` would overlap lowered at `start`, facing
        `end`, at its driving height: a push "lowered onto" an object by the simulator's truth
        (the push models say such a push moves nothing; it lands on the object instead). Nothing
        is moved or stepped."""
        c = self.client
        start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
        d = end - start
        if np.linalg.norm(d) < 1e-4:
            return []
        half = [PUSHER_HALF_THICKNESS, half_width, PUSHER_HALF_HEIGHT]
        orn = pb.getQuaternionFromEuler([0, 0, math.atan2(d[1], d[0])])
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        probe = pb.createMultiBody(0.0, col, -1, [start[0], start[1], half[2] + PUSHER_CLEARANCE], orn, physicsClientId=c)
        try:
            return [i for i, body in enumerate(self.bodies)
                    if any(p[8] < 0.0 for p in pb.getClosestPoints(probe, body, 0.0, physicsClientId=c))]
        finally:
            # Its shape stays, as `push`'s does: PyBullet refuses to remove a shape a body used.
            pb.removeBody(probe, physicsClientId=c)

    def push(self, start, end, half_width=0.015, speed=0.1, every=None, callback=None):
        """Drives a kinematic flat pusher (`2 · half_width` wide across the push) from `start`
        to `end` (x, y) a little above the table with physics stepping, then lifts it away.
        With `every` (metres) and `callback`, calls `callback()` after each `every` of travel
        (to observe during the push) and at its end."""
        c = self.client
        start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
        length = np.linalg.norm(end - start)
        if length < 1e-4:
            return
        d = (end - start) / length
        yaw = math.atan2(d[1], d[0])
        half = [PUSHER_HALF_THICKNESS, half_width, PUSHER_HALF_HEIGHT]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.2, 0.2, 0.2, 1], physicsClientId=c)
        orn = pb.getQuaternionFromEuler([0, 0, yaw])
        z = half[2] + PUSHER_CLEARANCE
        # Lowered at the start point from above: it sits on whatever is there, as a real one would.
        pusher = pb.createMultiBody(1.0, col, vis, [start[0], start[1], 0.2], orn, physicsClientId=c)
        hold = pb.createConstraint(pusher, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                   [start[0], start[1], 0.2], childFrameOrientation=orn, physicsClientId=c)
        lower = [np.array([start[0], start[1], zz]) for zz in np.linspace(0.2, z, 40)]
        steps = max(int(length / speed * HZ), 1)
        travel = [np.array([*(start + d * length * (k + 1) / steps), z]) for k in range(steps)]
        lift = [np.array([end[0], end[1], zz]) for zz in np.linspace(z, 0.2, 40)]
        marks = set()
        if every and callback:
            marks = {min(int(round(steps * m * every / length)), steps) - 1 for m in range(1, int(length / every) + 1)}
        for i, p in enumerate(lower + travel + lift):
            pb.changeConstraint(hold, p.tolist(), jointChildFrameOrientation=orn, maxForce=200, physicsClientId=c)
            pb.stepSimulation(physicsClientId=c)
            if i - len(lower) in marks:
                callback()
        pb.removeConstraint(hold, physicsClientId=c)
        pb.removeBody(pusher, physicsClientId=c)
        self.settle()
