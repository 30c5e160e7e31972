"""Detector-level sensors and their categorical symbols (pure ``jax.numpy``, one robot).

Readings are simulated from the physics state with Gaussian noise; each
failure model's channels are thresholded readings (symbol 0 nominal):

===============  ==============  =======================================================
model            channel         symbol from reading
===============  ==============  =======================================================
vision(X)        similarity      recognition score s of X: ``high`` s >= 0.80,
                                 ``medium`` 0.60 <= s < 0.80, ``low`` s < 0.60;
                                 healthy s ~ N(0.92, 0.04), faulty+lowsim s ~ N(0.50, 0.10).
                                 Missing (-1) when X is not in the camera's view.
vision(X)        size_conflict   relative error of segmented size vs. the class size:
                                 ``conflict`` if > 0.25 (noise 5 %), else ``agree``; -1 unseen.
localization     pose_offset     d = |odom_xy - feature_xy| + 0.3 |odom_yaw - feature_yaw|:
                                 ``small`` d < 0.06, ``medium`` d < 0.15, ``large`` otherwise.
gripper          pressure        touch force of both fingers (N, noise 0.03 N). When a grip
                                 is expected: ``expected`` min >= 5 or the fingers closed
                                 fully (< 1 cm) on nothing (a grasp that missed: the
                                 gripper did what it was told), ``weak`` max >= 0.1,
                                 ``none`` otherwise. When no grip is expected: ``expected``
                                 if both < 0.1 N, else ``weak`` (unexpected contact).
                                 Missing (-1) while the fingers settle (the first 4 steps
                                 of closing, the first 2 of opening): one finger touches
                                 first, any reading is normal then.
external         scene           is the target where the robot believes (its scene map)?
                                 Depth-based position of X (feature-pose frame) vs. the map:
                                 ``consistent`` < 0.10 m, ``uncertain`` < 0.25 m,
                                 ``inconsistent`` otherwise or if X is missing where the
                                 map puts it in view; -1 if the map position is out of view.
===============  ==============  =======================================================

The camera's view: 0.1-5 m ahead, bearing within +-1 rad.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp

F32 = jnp.float32


@dataclasses.dataclass(frozen=True)
class Thresholds:
    sim_high: float = 0.80
    sim_medium: float = 0.60
    size_conflict: float = 0.25
    pose_small: float = 0.06
    pose_medium: float = 0.15
    pose_yaw_weight: float = 0.3
    press_expected: float = 5.0
    press_contact: float = 0.1
    finger_empty: float = 0.01
    scene_consistent: float = 0.10
    scene_uncertain: float = 0.25


@dataclasses.dataclass(frozen=True)
class Noise:
    detect_xy: float = 0.01      # recognition position (m)
    depth_xy: float = 0.02       # depth-based position (m)
    size: float = 0.05           # relative
    sim: float = 0.04
    sim_faulty_mean: float = 0.50
    sim_faulty_std: float = 0.10
    feature_xy: float = 0.015    # feature-based localisation (m)
    feature_yaw: float = 0.01
    odom_xy: float = 0.003       # per observation step
    odom_yaw: float = 0.003
    touch: float = 0.03          # N


def wrap(a):
    return (a + jnp.pi) % (2 * jnp.pi) - jnp.pi


def to_frame(pose, xy):
    """``xy`` ``[..., 2]`` (world) in the frame of ``pose`` ``[3]`` (x, y, yaw)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    d = xy - pose[:2]
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def from_frame(pose, rel):
    """``rel`` ``[..., 2]`` in the frame of ``pose`` -> world."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return pose[:2] + jnp.stack([c * rel[..., 0] - s * rel[..., 1], s * rel[..., 0] + c * rel[..., 1]], -1)


def in_view(rel):
    r = jnp.linalg.norm(rel, axis=-1)
    return (rel[..., 0] > 0.1) & (r < 5.0) & (jnp.abs(jnp.arctan2(rel[..., 1], rel[..., 0])) < 1.0)


def similarity_symbol(score, visible, th: Thresholds):
    s = jnp.where(score >= th.sim_high, 0, jnp.where(score >= th.sim_medium, 1, 2))
    return jnp.where(visible, s, -1).astype(jnp.int8)


def size_symbol(size_ratio, visible, th: Thresholds):
    s = (jnp.abs(size_ratio - 1.0) > th.size_conflict).astype(jnp.int32)
    return jnp.where(visible, s, -1).astype(jnp.int8)


def pose_offset(odom, feature, th: Thresholds):
    return (jnp.linalg.norm(odom[:2] - feature[:2])
            + th.pose_yaw_weight * jnp.abs(wrap(odom[2] - feature[2])))


def pose_symbol(offset, th: Thresholds):
    return jnp.where(offset < th.pose_small, 0, jnp.where(offset < th.pose_medium, 1, 2)).astype(jnp.int8)


def pressure_symbol(touch, expect_grip, th: Thresholds, settling=False, finger_q=None):
    lo, hi = jnp.min(touch), jnp.max(touch)
    empty = False if finger_q is None else (jnp.max(finger_q) < th.finger_empty) & (hi < th.press_contact)
    grip = jnp.where((lo >= th.press_expected) | empty, 0, jnp.where(hi >= th.press_contact, 1, 2))
    free = jnp.where(hi < th.press_contact, 0, 1)
    return jnp.where(settling, -1, jnp.where(expect_grip, grip, free)).astype(jnp.int8)


def scene_symbol(dist, detected, map_in_view, th: Thresholds):
    s = jnp.where(dist < th.scene_consistent, 0, jnp.where(dist < th.scene_uncertain, 1, 2))
    s = jnp.where(detected, s, 2)
    return jnp.where(map_in_view | detected, s, -1).astype(jnp.int8)
