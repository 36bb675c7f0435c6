"""The robots that execute a session's actions in the simulator.

`Panda`: a Franka Emika Panda from PyBullet's bundled models (`franka_panda/panda.urdf`) at the
table's edge. Inverse kinematics with a null-space rest pose; every motion is a Cartesian path
followed by the joint position controllers with physics stepping; the fingers close under a
force limit and hold the object by friction alone (never welded, never teleported). A pick is
checked three ways (the fingers did not close fully, both fingers touch the object, the object
rose with the hand); the arm parks out of the table's way before every observation.

`Ideal`: the planner's dynamics executed exactly (the object follows the planned transform
rigidly; pushes by a floating flat pusher): the ablation the arm is compared with.
"""

import math

import numpy as np
import pybullet as pb

from .world import HZ

# The arm's base at the table's edge (the table spans ±0.45 m), its shoulder 0.333 m above it,
# the farthest its wrist (the flange, panda_link8) gets from the shoulder, and the hand's length
# from the flange to the grasp point. Measured by inverse kinematics with the hand pointing down
# over the table: the flange reaches 0.828 m at full stretch, grasp points whose flange is
# within 0.81 m are reached to 0.5 mm, and 0.815 m to 2 mm.
BASE = (-0.56, 0.0, 0.0)
SHOULDER = (BASE[0], BASE[1], BASE[2] + 0.333)
REACH = 0.81
WRIST = 0.105
ARM = list(range(7))
FINGERS = (9, 10)
TCP = 11  # panda_grasptarget: z along the approach, fingers along its y
# The null-space rest pose (elbow up, hand down) and the parked pose, folded back over the base
# out of the cameras' view of the table.
REST = [0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.785]
PARK = [0.0, -1.6, 0.0, -2.9, 0.0, 1.9, 0.785]
# Joint torques and the grip: the Panda's 87 / 12 N·m limits; 40 N per finger (its continuous
# grip force is 70 N).
ARM_FORCE = [87.0] * 4 + [12.0] * 3
GRIP_FORCE = 40.0
GRIP_S = 0.4  # how long the fingers are given to open or close
# Letting go: the fingers open fully (where the grasp planner checked them clear of the object)
# in steps over this long (about 5 cm/s). Opened at once, the position controller flings them
# apart and the squeezed contacts kick the object as they part (a duck set down upright rolled
# onto its side); opened only a little past the object's width, a finger dragged a duck's
# wider head up on the retreat.
RELEASE_S = 0.8
RELEASE_STEPS = 16
OPEN = 0.04  # each finger, metres
# Cartesian paths are followed in steps of this (metres) at this speed (m/s).
PATH_STEP = 0.01
# ...turning the hand by at most this per step (radians: 45°/s at the carrying speed).
TURN_STEP = 0.07
SPEED = 0.25
PUSH_SPEED = 0.1
# Carrying is slower (a rim-held mug swings like a pendulum), the hand waits this long above
# the place for it to settle, and lets go this high above where the plan sets the object down.
CARRY_SPEED = 0.12
PAUSE_S = 0.4
# The hand's height between a pick and a place and before parking: a carried object (held up
# to 10 cm below the hand, as tall as 10 cm) clears every object on the table.
TRANSIT_Z = 0.32
RELEASE = 0.003
# A grasp holds when the fingers stop at least this far apart and the object rises with the hand
# by at least this fraction of the lift.
MIN_HELD_WIDTH = 0.003
MIN_RISE = 0.5
# Where the pushing fingertips ride above the table, and where the hand waits above a push.
PUSH_TCP_Z = 0.03
# Half a finger's width: how far the closed fingers' front is ahead of the hand's centre along
# the push (measured: a 17 cm push left the box 1.1 cm farther than the path's end).
PUSH_LEAD = 0.01
ABOVE = 0.15


def orientation(closing, approach):
    """The hand's quaternion (x, y, z, w) for a grasp frame: z along `approach`, y along
    `closing`."""
    z = np.asarray(approach, np.float64)
    z /= np.linalg.norm(z)
    y = np.asarray(closing, np.float64)
    y = y - z * (y @ z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    m = np.stack([x, y, z], 1)
    # Shepperd's method.
    t = np.trace(m)
    if t > 0:
        s = math.sqrt(t + 1.0) * 2
        return [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (m[j, i] + m[i, j]) / s
    q[k] = (m[k, i] + m[i, k]) / s
    q[3] = (m[k, j] - m[j, k]) / s
    return q


class Panda:
    """The simulated arm (module doc). `execute(action, world)` returns (outcome, record)."""

    name = "panda"
    # When the session counts an object placed, per skill. Picked and placed: the arm sets a mug
    # down a median 0.7 cm and 5° from where it is asked to (20 seeds), a quarter of them past
    # 1 cm or 8°, so the session's default (1 cm, 7.5°: half the success tolerances, for an
    # executor that puts objects exactly) would place them again and again; three quarters of
    # the tolerances leave room for that. Pushed: the default, as for the ideal executor; the
    # push is planned again from each observation, and three quarters let episodes stop at
    # 15-17° of true yaw error (the goal match's yaw is good to about 5°).
    placed = {"pick-place": {"placed_m": 0.015, "placed_deg": 11.0}, "push": {}}

    def __init__(self, client):
        self.client = c = client
        self.arm = pb.loadURDF("franka_panda/panda.urdf", BASE, useFixedBase=True, physicsClientId=c)
        info = [pb.getJointInfo(self.arm, j, physicsClientId=c) for j in ARM]
        self.lower = [i[8] for i in info]
        self.upper = [i[9] for i in info]
        self.ranges = [u - lo for lo, u in zip(self.lower, self.upper)]
        for link in FINGERS:
            pb.changeDynamics(self.arm, link, lateralFriction=1.5, spinningFriction=0.3, physicsClientId=c)
        self.fingers = OPEN
        self.park(instant=True)

    def reach(self):
        """(shoulder, radius, wrist): what the session keeps grasps and places within."""
        return SHOULDER, REACH, WRIST

    # --- motion -------------------------------------------------------------------------
    def _joints(self):
        return [s[0] for s in pb.getJointStates(self.arm, ARM, physicsClientId=self.client)]

    def _command(self, q):
        c = self.client
        pb.setJointMotorControlArray(self.arm, ARM, pb.POSITION_CONTROL, targetPositions=q, forces=ARM_FORCE,
                                     physicsClientId=c)
        pb.setJointMotorControlArray(self.arm, list(FINGERS), pb.POSITION_CONTROL,
                                     targetPositions=[self.fingers] * 2, forces=[GRIP_FORCE] * 2, physicsClientId=c)

    def _step(self, n=1):
        for _ in range(n):
            pb.stepSimulation(physicsClientId=self.client)

    def _ik(self, pos, orn):
        q = pb.calculateInverseKinematics(
            self.arm, TCP, list(pos), orn, lowerLimits=self.lower, upperLimits=self.upper, jointRanges=self.ranges,
            restPoses=REST, maxNumIterations=200, residualThreshold=1e-5, physicsClientId=self.client)
        return list(q[:7])

    def _free_ik(self, pos, orn):
        """Inverse kinematics without the joint limits (the limited solver clamps a joint at its
        stop, which hides that a pose needs more than the joint has)."""
        return list(pb.calculateInverseKinematics(self.arm, TCP, list(pos), orn, maxNumIterations=200,
                                                  residualThreshold=1e-5, physicsClientId=self.client)[:7])

    def tcp(self):
        s = pb.getLinkState(self.arm, TCP, computeForwardKinematics=True, physicsClientId=self.client)
        return np.asarray(s[4]), s[5]

    def move_to(self, pos, orn, speed=SPEED):
        """Follows the straight line from the hand's position to `pos` at `speed`."""
        start, start_orn = self.tcp()
        pos = np.asarray(pos, np.float64)
        # The orientation turns along the path too, at most TURN_STEP per path step.
        dot = min(abs(float(np.dot(start_orn, orn))), 1.0)
        turn = 2 * math.acos(dot)
        n = max(int(np.linalg.norm(pos - start) / PATH_STEP), int(turn / TURN_STEP), 1)
        per = max(int(PATH_STEP / speed * HZ), 1)
        for k in range(1, n + 1):
            q = pb.getQuaternionSlerp(start_orn, orn, k / n)
            self._command(self._ik(start + (pos - start) * k / n, q))
            self._step(per)
        self._settle_arm(pos, orn)

    def _settle_arm(self, pos, orn, tolerance=0.002, limit=HZ):
        # The inverse kinematics is solved again from where the arm is each time: one solve
        # from a pose far from the goal can stop short of it (a folded elbow near the base
        # left the hand 3 cm above a grasp), and each solve from nearer gets closer.
        for _ in range(limit // 8):
            self._command(self._ik(pos, orn))
            self._step(8)
            if np.linalg.norm(self.tcp()[0] - pos) < tolerance:
                return

    @staticmethod
    def _transit(pos):
        """`pos` raised to the transit height."""
        return np.array([pos[0], pos[1], max(pos[2], TRANSIT_Z)])

    def _hold(self, q, seconds):
        """Holds the arm at joint targets `q` (the fingers at theirs) for `seconds`."""
        self._command(q)
        self._step(int(seconds * HZ))

    def grip(self, width):
        """Opens to `width` per finger (or closes, width 0) under the force limit."""
        self.fingers = width
        self._hold(self._joints(), GRIP_S)

    def release(self):
        """Opens the fingers gradually from the held width to fully open (RELEASE_S)."""
        start = self.opening() / 2
        for k in range(1, RELEASE_STEPS + 1):
            self.fingers = start + (OPEN - start) * k / RELEASE_STEPS
            self._hold(self._joints(), RELEASE_S / RELEASE_STEPS)

    def opening(self):
        return sum(s[0] for s in pb.getJointStates(self.arm, list(FINGERS), physicsClientId=self.client))

    def park(self, instant=False):
        if instant:
            for j, q in zip(ARM, PARK):
                pb.resetJointState(self.arm, j, q, physicsClientId=self.client)
            for j in FINGERS:
                pb.resetJointState(self.arm, j, self.fingers, physicsClientId=self.client)
            self._command(PARK)
            return
        pos, orn = self.tcp()
        self.move_to(self._transit(pos + np.array([0.0, 0.0, 0.05])), orn)
        current = np.asarray(self._joints())
        for k in range(1, 41):
            self._command(list(current + (np.asarray(PARK) - current) * k / 40))
            self._step(6)
        self._step(int(0.2 * HZ))

    def _wrist(self, pose, place):
        """The hand's orientations at the grasp and at the place. A parallel gripper is the same
        turned half a turn about its approach, so the closing direction's sign is free: the one
        that keeps the wrist (joint 7) farthest inside its limits at both poses is taken; a large
        planned turn would otherwise drive it into its stop."""
        best = None
        for sign in (1.0, -1.0):
            orns = [orientation(sign * np.asarray(p["closing"]), p["approach"]) for p in (pose, place)]
            pick_q7, place_q7 = (self._free_ik(p["centre"], o)[6] for p, o in zip((pose, place), orns))
            # The carry turns the wrist continuously from the pick: the place's angle is the
            # pick's plus the shorter way round to the free solution's.
            q7 = [pick_q7, pick_q7 + (place_q7 - pick_q7 + math.pi) % (2 * math.pi) - math.pi]
            margin = min(min(q - self.lower[6], self.upper[6] - q) for q in q7)
            if best is None or margin > best[0]:
                best = (margin, orns)
        return best[1]

    def touching(self, body):
        return all(pb.getContactPoints(self.arm, body, linkIndexA=f, physicsClientId=self.client) for f in FINGERS)

    # --- skills -------------------------------------------------------------------------
    def execute(self, action, world, body):
        """Executes a session's action on simulated `body` (None: nothing under the keypoints)."""
        if action["kind"] == "push":
            return self.push(action["start"], action["end"], world), {}
        return self.pick_place(action["grasp"], body, world)

    def pick_place(self, grasp, body, world):
        """Approach, close, check, carry, place, open, retreat, park: ("executed" | "failed",
        {"grasp_held", "why"})."""
        pose, place = grasp["pose"], grasp["place"]
        orn, porn = self._wrist(pose, place)
        # Fully open, as the grasp planner checked the fingers clear of everything: a narrower
        # opening puts the fingers where nothing was checked (an object wider above its
        # contacts than the opening is, a duck's head, was knocked over so).
        self.grip(OPEN)
        self.move_to(grasp["pre_grasp"], orn)
        self.move_to(pose["centre"], orn, speed=SPEED / 2)
        self.grip(0.0)
        record = {"grasp_held": False}
        z0 = world.height(body) if body is not None else None
        if self.opening() < MIN_HELD_WIDTH or body is None or not self.touching(body):
            record["why"] = "missed: the fingers closed on nothing" if self.opening() < MIN_HELD_WIDTH else "missed: a finger does not touch the object"
            self.grip(OPEN)
            self.park()
            return "failed", record
        lift = np.asarray(grasp["pre_grasp"]) - np.asarray(pose["centre"])
        self.move_to(grasp["pre_grasp"], orn, speed=SPEED / 2)
        rise = world.height(body) - z0
        if rise < MIN_RISE * np.linalg.norm(lift):
            record["why"] = f"slipped: the object rose {rise * 100:.1f} cm of {np.linalg.norm(lift) * 100:.0f}"
            self.grip(OPEN)
            self.park()
            return "failed", record
        record["grasp_held"] = True
        # Carried at the transit height, clear of every other object, then down to the place.
        self.move_to(self._transit(self.tcp()[0]), orn, speed=CARRY_SPEED)
        self.move_to(self._transit(grasp["pre_place"]), porn, speed=CARRY_SPEED)
        self.move_to(grasp["pre_place"], porn, speed=CARRY_SPEED)
        self._hold(self._ik(grasp["pre_place"], porn), PAUSE_S)  # let the object stop swinging
        self.move_to(np.asarray(place["centre"]) + np.array([0.0, 0.0, RELEASE]), porn, speed=SPEED / 4)
        self.release()
        self.move_to(grasp["pre_place"], porn, speed=SPEED / 2)
        self.move_to(self._transit(grasp["pre_place"]), porn)
        self.park()
        world.settle()
        return "executed", record

    def push(self, start, end, world):
        """The closed fingers lowered at `start` and driven along the table to `end`."""
        start, end = np.asarray(start, np.float64), np.asarray(end, np.float64)
        d = end - start
        if np.linalg.norm(d) < 1e-4:
            return "executed"
        d /= np.linalg.norm(d)
        closing = np.array([-d[1], d[0], 0.0])
        orn = orientation(closing, (0.0, 0.0, -1.0))
        # The push model's pusher is a line through the path; the fingers' leading faces are
        # PUSH_LEAD ahead of the hand's centre, so the hand runs that much behind it.
        start, end = start - d * PUSH_LEAD, end - d * PUSH_LEAD
        self.grip(0.0)
        self.move_to([start[0], start[1], ABOVE], orn)
        self.move_to([start[0], start[1], PUSH_TCP_Z], orn, speed=SPEED / 2)
        self.move_to([end[0], end[1], PUSH_TCP_Z], orn, speed=PUSH_SPEED)
        self.park()
        world.settle()
        return "executed"


class Ideal:
    """The planner's dynamics executed exactly (module doc)."""

    name = "ideal"
    placed = {"pick-place": {}, "push": {}}

    def __init__(self, client):
        self.client = client

    def reach(self):
        return None

    def execute(self, action, world, body):
        if action["kind"] == "push":
            world.push(np.asarray(action["start"], np.float64), np.asarray(action["end"], np.float64))
            return "executed", {}
        if body is None:
            return "failed", {"why": "no object under the keypoints"}
        world.pick_place(world.bodies.index(body), np.asarray(action["object_transform"], np.float64))
        return "executed", {}
