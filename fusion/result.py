"""What one fusion step returns: the estimate and every intermediate that led to it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class StepResult:
    """One frame group's outcome, built by keyword. From ``step`` every array is fresh (safe to
    keep); from `fusion.BlockResult.frame` they are views into that block's fresh arrays.

    Shapes: S sensors, J joints. Per-observation (S, J) arrays are indexed by the joint an
    observation was fused into: for a ``swapped`` sensor, column "left elbow" holds what it
    reported as the right elbow. A float entry with no observation behind it is NaN, and so is
    every intermediate a method does not compute (the raw baselines have no likelihood, the
    position model no velocity). Variances are per axis: with isotropic noise and an isotropic
    start the three axes share them exactly.
    """

    t_ns: int
    """Grid time of the frame group, ns."""
    dt_s: float
    """Interval the prediction spanned, s: measured from the timestamps, nominal on the first
    frame or where the timestamp did not advance."""
    d2: np.ndarray
    """(S, J) squared Mahalanobis distance of each observation from the predicted position."""
    likelihood: np.ndarray
    """(S, J) normalised likelihood exp(-d2 / 2), in (0, 1]."""
    vote: np.ndarray
    """(S, J) int8 motion vote: +1 moved (farther than theta_f from the previous estimate),
    -1 still, 0 no vote (no observation, or the joint is (re)initialised: nothing to move from)."""
    likelihood_noise: np.ndarray
    """(S, J) noise variance from the likelihood alone, r0 / max(l, l_min), m^2."""
    noise: np.ndarray
    """(S, J) final noise variance of each observation after the vote rules and the inferred
    gain: the variance it is fused with, m^2."""
    fast: np.ndarray
    """(J,) bool: fast-movement joint (moved votes outnumber still votes)."""
    theta: np.ndarray
    """(S, J) motion-vote threshold each vote was cast with, m: ``theta_f``, or with adaptive
    theta max(theta_f, k sigma(z)) at the observation's depth z; NaN where no vote was cast."""
    swapped: np.ndarray
    """(S,) bool: the sensor's left/right joints were relabelled (swap correction) before
    scoring."""
    fused_measurement: np.ndarray
    """(J, 3) inverse-variance weighted mean of the joint's observations, m."""
    fused_noise: np.ndarray
    """(J,) variance of the fused measurement, 1 / sum(1 / noise), m^2."""
    innovation: np.ndarray
    """(J, 3) fused measurement minus predicted position, m (NaN on (re)initialisation)."""
    position: np.ndarray
    """(J, 3) estimated position after this frame, m (NaN while a joint was never observed)."""
    velocity: np.ndarray
    """(J, 3) estimated velocity, m/s (NaN for the position model, which has none)."""
    position_variance: np.ndarray
    """(J,) posterior position variance per axis, m^2: the covariance diagonal's position part."""
    velocity_variance: np.ndarray
    """(J,) posterior velocity variance per axis, (m/s)^2 (NaN for the position model)."""
    position_velocity_covariance: np.ndarray
    """(J,) posterior position-velocity covariance per axis, m^2/s (NaN for the position model):
    with the variances, the whole per-axis covariance, which smoothing needs."""
    reinitialised: np.ndarray
    """(J,) bool: the joint was (re)initialised from this frame's observations (first sighting,
    or unseen longer than ``reinit_after_s``)."""
    process_noise: np.ndarray
    """(J,) process noise q_accel the joint's next prediction uses, m^2/s^3: adapted from its
    innovations with ``adaptive_process_noise``, else the configured one (``q_accel``, or
    ``q_position`` in m^2/s with the position model); NaN for the raw baselines."""
    recovered: np.ndarray
    """(J,) bool: track recovery restarted the joint at this frame (its sensors agreed among
    themselves and not with the prediction for ``recovery_frames`` frames); such a frame is also
    ``reinitialised``."""
    predicted: np.ndarray
    """(J,) bool: the joint has no observation this frame and its estimate is a prediction
    within ``coast_horizon_s`` of its last observation (skeleton-aware coasting; past the
    horizon the estimate is NaN). Without coasting: any estimate without an observation."""
    bone_length: np.ndarray
    """(J,) learned length of the bone from the joint's parent, m (skeleton-aware coasting,
    ``bone_length_source``; what coasting and the bone-length projection keep the joint at;
    NaN for a root, before it is learned, and without coasting)."""
    mirror_recovered: np.ndarray
    """(J,) bool: facing recovery exchanged this (paired) joint's state with its mirror's at
    this frame (the feet showed the body facing against its predicted torso for
    ``facing_recovery_frames`` frames)."""
