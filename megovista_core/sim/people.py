"""The wearer's arms and hands, and bystanders, as time functions.

Hands are driven through the one hand model of the house (:mod:`megovista_core.mano`):
a wrist trajectory of reach-and-hold motions 0.25–0.6 m from the head, a forearm from
two-link arm IK (elbow down and out), wrist flexion / deviation / pronation within range,
and finger articulation that blends grasp presets in anatomical angles, inside the
range of motion. Bystanders sit across or beside the table, their hands 0.8–1.5 m from the
wearer's head.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from megovista_core.geometry.so3 import so3_exp, so3_log
from megovista_core.mano.anatomy import anatomical_to_pose, rom_limits_rad
from megovista_core.mano.layer import builtin_hand_layer
from megovista_core.sim.motion import HeadMotion
from megovista_core.sim.signals import MinJerkPath, SineSum

Array = NDArray[np.float64]
UPPER_ARM = 0.29
FOREARM = 0.26

# Grasp presets: anatomical angles (degrees) per MANO joint (flexion, abduction, twist).
_F = {  # finger presets: (MCP flex, PIP flex, DIP flex)
    "relaxed": (20, 30, 15), "open": (0, 5, 0), "power": (70, 95, 55), "hook": (10, 80, 50),
    "pinch": (45, 50, 20), "point": (0, 5, 0)}
_T = {  # thumb presets: (CMC flex, CMC abd, MCP flex, IP flex)
    "relaxed": (10, 20, 10, 10), "open": (-10, 35, 0, 0), "power": (40, 10, 45, 50),
    "pinch": (35, 30, 30, 20), "lateral": (30, 5, 20, 30)}
_PRESETS = {
    "relaxed": ("relaxed",) * 4 + ("relaxed",),
    "open": ("open",) * 4 + ("open",),
    "power": ("power",) * 4 + ("power",),
    "pinch": ("pinch", "relaxed", "relaxed", "relaxed", "pinch"),
    "point": ("point", "power", "power", "power", "lateral"),
    "tripod": ("pinch", "pinch", "relaxed", "relaxed", "pinch"),
    "hook": ("hook",) * 4 + ("relaxed",),
}
# MANO finger order in the 15 joints: index, middle, pinky, ring, thumb.
_SPREAD = {"index": -1.0, "middle": 0.0, "pinky": 1.3, "ring": 0.6}


def preset_angles(name: str, rng: np.random.Generator | None = None, spread_deg: float = 0.0) -> Array:
    """(15, 3) anatomical angles (radians) of a grasp preset, optionally jittered."""
    idx, mid, ring, lit, th = _PRESETS[name]
    a = np.zeros((15, 3))
    for k, (finger, preset) in enumerate((("index", idx), ("middle", mid), ("pinky", lit), ("ring", ring))):
        a[3 * k: 3 * k + 3, 0] = _F[preset]
        a[3 * k, 1] = _SPREAD[finger] * spread_deg
    c_flex, c_abd, m_flex, i_flex = _T[th]
    a[12] = (c_flex, c_abd, 0)
    a[13, 0] = m_flex
    a[14, 0] = i_flex
    if rng is not None:
        a[:, 0] += rng.normal(0, 6, 15)
        a[:, 1] += rng.normal(0, 2, 15)
        a[:, 2] += rng.normal(0, 2, 15)
    a = np.radians(a)
    lim = rom_limits_rad()
    return np.clip(a, lim[..., 0] * 0.95, lim[..., 1] * 0.95)


def _basis(fwd: Array, up: Array) -> Array:
    x = fwd / np.linalg.norm(fwd, axis=-1, keepdims=True)
    z = up - x * (up * x).sum(-1, keepdims=True)
    z /= np.linalg.norm(z, axis=-1, keepdims=True)
    y = np.cross(z, x)
    return np.stack([x, y, z], -1)


def _rx(a: Array) -> Array:
    return so3_exp(np.stack([a, np.zeros_like(a), np.zeros_like(a)], -1))


def _ry(a: Array) -> Array:
    return so3_exp(np.stack([np.zeros_like(a), a, np.zeros_like(a)], -1))


def _rz(a: Array) -> Array:
    return so3_exp(np.stack([np.zeros_like(a), np.zeros_like(a), a], -1))


@dataclass
class HandState:
    """One hand at sampled times.

    Attributes:
        global_orient: (T, 3). hand_pose: (T, 45). transl: (T, 3) wrist, world, metres.
        joints: (T, 21, 3) world, OpenPose order. elbow: (T, 3). shoulder: (T, 3).
    """

    global_orient: Array
    hand_pose: Array
    transl: Array
    joints: Array
    elbow: Array
    shoulder: Array


@dataclass
class Arm:
    """An arm and hand of one person, as time functions in that person's body frame.

    The body frame: origin at the neck pivot, x forward, y left, z up (rotated by
    ``heading`` about world z).
    """

    side: str
    betas: Array
    wrist_path: MinJerkPath            # (3,) in the body frame
    tremor: tuple[SineSum, SineSum, SineSum]
    articulation: MinJerkPath          # (15, 3) anatomical angles
    pronation: MinJerkPath
    flexion: MinJerkPath
    deviation: MinJerkPath
    shoulder_in_body: Array
    layer: object = field(repr=False, default=None)

    def __post_init__(self) -> None:
        self.layer = builtin_hand_layer(self.side)

    def state(self, t: Array, body_R: Array, body_p: Array) -> HandState:
        """Evaluate at times ``t`` (T,) for a body pose (T, 3, 3), (T, 3)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        wrist_b = self.wrist_path.value(t) + np.stack([s.value(t) for s in self.tremor], -1)
        shoulder_b = np.broadcast_to(self.shoulder_in_body, wrist_b.shape)
        sign = 1.0 if self.side == "left" else -1.0
        # Two-link IK with the elbow pointing down and outwards.
        v = wrist_b - shoulder_b
        D = np.linalg.norm(v, axis=-1, keepdims=True)
        D = np.clip(D, 0.12, UPPER_ARM + FOREARM - 1e-3)
        u = v / np.linalg.norm(v, axis=-1, keepdims=True)
        wrist_b = shoulder_b + u * D
        a = (UPPER_ARM**2 - FOREARM**2 + D**2) / (2 * D)
        h = np.sqrt(np.maximum(UPPER_ARM**2 - a**2, 0))
        e = np.array([0.0, 0.6 * sign, -1.0])
        w = e - u * (u @ e)[..., None]
        w /= np.linalg.norm(w, axis=-1, keepdims=True)
        elbow_b = shoulder_b + a * u + h * w
        fwd = wrist_b - elbow_b
        up = np.broadcast_to(np.array([0.0, 0.0, 1.0]), fwd.shape)
        if self.side == "left":
            B = _basis(fwd, up)
            B = np.stack([-B[..., 0], np.cross(B[..., 2], -B[..., 0]), B[..., 2]], -1)
            flex = _ry(-self.flexion.value(t))
        else:
            B = _basis(fwd, up)
            flex = _ry(self.flexion.value(t))
        R_body_hand = B @ _rx(self.pronation.value(t)) @ flex @ _rz(self.deviation.value(t))
        R_world_hand = body_R @ R_body_hand
        wrist_w = np.einsum("tij,tj->ti", body_R, wrist_b) + body_p
        elbow_w = np.einsum("tij,tj->ti", body_R, elbow_b) + body_p
        shoulder_w = np.einsum("tij,tj->ti", body_R, shoulder_b) + body_p
        go = so3_log(R_world_hand)
        pose = anatomical_to_pose(self.articulation.value(t), self.side)
        joints = self.layer.joints_numpy(go, pose, self.betas, wrist_w)
        return HandState(go, pose, wrist_w, joints, elbow_w, shoulder_w)


def _reach_targets(rng: np.random.Generator, duration: float, side: str, head_in_body: Array,
                   table_z: float, dist_range: tuple[float, float], x_range: tuple[float, float],
                   y_range: tuple[float, float], speed: tuple[float, float],
                   hold: tuple[float, float], shoulder: Array) -> MinJerkPath:
    sign = 1.0 if side == "left" else -1.0
    times, values = [-1.0], []

    def sample() -> Array:
        for _ in range(200):
            p = np.array([rng.uniform(*x_range), sign * rng.uniform(*y_range),
                          rng.uniform(table_z + 0.05, table_z + 0.28)])
            dist = np.linalg.norm(p - head_in_body)
            if dist_range[0] <= dist <= dist_range[1] and np.linalg.norm(p - shoulder) < 0.53:
                return p
        return p

    p = sample()
    values.append(p)
    t = -1.0
    while t < duration + 1.0:
        t += rng.uniform(*hold)
        times.append(t)
        values.append(p)
        q = sample()
        t += max(1.875 * np.linalg.norm(q - p) / rng.uniform(*speed), 0.25)
        times.append(t)
        values.append(q)
        p = q
    return MinJerkPath(np.asarray(times), np.asarray(values))


def _angle_path(rng: np.random.Generator, duration: float, lo: float, hi: float,
                hold: tuple[float, float], seg: tuple[float, float]) -> MinJerkPath:
    times, values = [-1.0], [rng.uniform(lo, hi)]
    t = -1.0
    while t < duration + 1.0:
        t += rng.uniform(*hold)
        times.append(t)
        values.append(values[-1])
        t += rng.uniform(*seg)
        times.append(t)
        values.append(rng.uniform(lo, hi))
    return MinJerkPath(np.asarray(times), np.asarray(values))


def _articulation(rng: np.random.Generator, duration: float, presets: list[str]) -> MinJerkPath:
    times, values = [-1.0], [preset_angles("relaxed", rng)]
    t = -1.0
    while t < duration + 1.0:
        t += rng.uniform(0.3, 1.8)
        times.append(t)
        values.append(values[-1])
        t += rng.uniform(0.3, 0.9)
        times.append(t)
        values.append(preset_angles(str(rng.choice(presets)), rng, spread_deg=rng.uniform(0, 12)))
    return MinJerkPath(np.asarray(times), np.stack(values))


def make_arm(rng: np.random.Generator, duration: float, side: str, betas: Array, table_z: float,
             head_in_body: Array, bystander: bool = False) -> Arm:
    """Sample one arm's motion in its body frame (see :class:`Arm`)."""
    sign = 1.0 if side == "left" else -1.0
    shoulder = np.array([-0.02, sign * 0.19, -0.06])
    d = np.radians
    if bystander:
        wrist = _reach_targets(rng, duration, side, head_in_body, table_z, (0.2, 0.55), (0.25, 0.5),
                               (0.0, 0.3), (0.15, 0.5), (0.5, 2.5), shoulder)
    else:
        wrist = _reach_targets(rng, duration, side, head_in_body, table_z, (0.27, 0.58), (0.2, 0.5),
                               (-0.04, 0.3), (0.3, 1.1), (0.2, 1.5), shoulder)
    tremor = tuple(SineSum.random(rng, 3, 0.002, 0.5, 3.0) for _ in range(3))
    presets = ["relaxed", "open", "power", "pinch", "point", "tripod", "hook"]
    return Arm(side, betas, wrist, tremor,  # type: ignore[arg-type]
               _articulation(rng, duration, presets),
               _angle_path(rng, duration, d(-20), d(70), (0.3, 2.0), (0.4, 1.0)),
               _angle_path(rng, duration, d(-25), d(35), (0.3, 2.0), (0.3, 0.8)),
               _angle_path(rng, duration, d(-15), d(15), (0.3, 2.0), (0.3, 0.8)),
               shoulder)


@dataclass
class Person:
    """A person: body pose in the world and two arms.

    Attributes:
        name: ``wearer`` or ``bystander{k}``.
        arms: {"left": Arm, "right": Arm}.
        heading: body yaw, radians. neck: fixed neck pivot (bystanders) or None (the
            wearer's body follows the head motion's torso).
        skin_bgr, cloth_bgr: albedo 0–1.
    """

    name: str
    arms: dict[str, Arm]
    heading: float
    neck: Array | None
    skin_bgr: Array
    cloth_bgr: Array
    head_motion: HeadMotion | None = None

    def body_pose(self, t: Array) -> tuple[Array, Array]:
        """(T, 3, 3), (T, 3): world_from_body at times t."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        c, s = np.cos(self.heading), np.sin(self.heading)
        R = np.broadcast_to(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), (len(t), 3, 3))
        if self.head_motion is not None:
            p = self.head_motion.torso_position(t)
        else:
            p = np.broadcast_to(self.neck, (len(t), 3))
        return np.ascontiguousarray(R), np.ascontiguousarray(p)

    def hands(self, t: Array) -> dict[str, HandState]:
        R, p = self.body_pose(t)
        return {side: arm.state(t, R, p) for side, arm in self.arms.items()}


SKIN_TONES = np.array([[0.55, 0.66, 0.86], [0.45, 0.57, 0.78], [0.33, 0.43, 0.62],
                       [0.22, 0.30, 0.45], [0.60, 0.70, 0.88]])


def make_wearer(rng: np.random.Generator, duration: float, head_motion: HeadMotion,
                table_z_world: float) -> Person:
    betas = np.clip(rng.normal(0, 0.7, 10), -2, 2)
    neck_z = head_motion.torso_origin[2]
    head_in_body = -head_motion.neck_in_head  # the head origin at rest, body frame
    arms = {s: make_arm(rng, duration, s, betas, table_z_world - neck_z, head_in_body) for s in ("left", "right")}
    return Person("wearer", arms, head_motion.heading, None, SKIN_TONES[rng.integers(len(SKIN_TONES))],
                  rng.uniform(0.15, 0.7, 3), head_motion)


def make_bystander(rng: np.random.Generator, k: int, duration: float, table_center: Array,
                   table_z_world: float) -> Person:
    """Bystander ``k``: across the table (k = 0), then at its sides."""
    seats = [(np.array([0.78, 0.0]), np.pi), (np.array([0.05, 1.0]), -np.pi / 2),
             (np.array([0.05, -1.0]), np.pi / 2), (np.array([0.9, 0.5]), np.pi)]
    off, heading = seats[k % len(seats)]
    neck = np.array([table_center[0] + off[0], table_center[1] + off[1] + rng.uniform(-0.1, 0.1), 1.13])
    betas = np.clip(rng.normal(0, 0.7, 10), -2, 2)
    head_in_body = np.array([0.07, 0.0, 0.12])
    arms = {s: make_arm(rng, duration, s, betas, table_z_world - neck[2], head_in_body, bystander=True)
            for s in ("left", "right")}
    return Person(f"bystander{k}", arms, heading, neck, SKIN_TONES[rng.integers(len(SKIN_TONES))],
                  rng.uniform(0.15, 0.8, 3))


def touch_hand(states: dict[str, dict[str, HandState]], t: Array, t0: float, t1: float,
               who: tuple[str, str] = ("bystander0", "right"), target: str = "left",
               ramp_s: float = 0.5, gap_m: float = 0.04) -> None:
    """Move a bystander's hand onto a wearer hand during [t0, t1] (a handover, a touch).

    The bystander's hand (and forearm) is shifted so that its middle-finger MCP comes within
    ``gap_m`` of the wearer hand's, ramping in and out over ``ramp_s``; ``states`` is edited
    in place, so rendering and truth see the same touch.
    """
    if who[0] not in states or target not in states.get("wearer", {}):
        return
    from dataclasses import replace

    a = np.clip(np.minimum(t - t0, t1 - t) / ramp_s, 0.0, 1.0)
    by, w = states[who[0]][who[1]], states["wearer"][target]
    u = by.joints[:, 0] - w.joints[:, 0]
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-9)
    s = a[:, None] * (w.joints[:, 9] + gap_m * u - by.joints[:, 9])
    states[who[0]][who[1]] = replace(by, joints=by.joints + s[:, None], transl=by.transl + s,
                                     elbow=by.elbow + s)
