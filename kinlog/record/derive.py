"""What a recording shows, derived from a chunk of frames in compiled passes: each sensor's
trust and diagnostics (`derive`), each skeleton's present points (`compact`) and each method's
errors against the mocap (`errors`).

Per chunk of n frames the recorder logs, for each of S sensors and J joints, sensor-major (a
sensor's (n, J) slice contiguous, so sending it copies nothing):

- **weight**: the observation's share of its fused joint's information, its inverse noise
  over the sum over the sensors (inverse-variance fusion weighs exactly so), summing to 1
  over the sensors that observed the joint; NaN where the sensor did not observe it, or no
  sensor did (methods without a noise model, whose noise is NaN everywhere, get NaN);
- **radius** of the sensor's point: ``SENSOR_RADIUS_MIN`` plus the span up to
  ``SENSOR_RADIUS_FULL`` times the weight of the joint the point was fused into (its mirror
  joint when the sensor's skeleton was swapped), clipped to [0, 1], NaN as 0;
- **noise** as a standard deviation in cm, ``100 sqrt(noise)``, shown as the display cap
  above it (and flagged capped); NaN stays NaN and is never capped, an infinite noise (an
  observation gated out) is capped;
- d2, the vote, theta in cm and the tracking state, as float64;

and per frame and sensor the share of its observed joints (finite noise) capped and
discontinuous (a cast vote, +1 or -1, against the joint's fast/slow class: Algorithm I step
3 gave it the joint's largest noise), NaN where it observed none. In numpy that was some
twenty passes and temporaries over (n, S, J) arrays, about a fifth of the recorder's own
work, most of it holding the GIL the next block's fusing needs; `derive` does it in one
compiled pass that releases the GIL, and the tests check it bit for bit against those numpy
expressions.

`compact` gives the points a Points3D column shows, as `kinlog.record.layout.present_points`
does in numpy (the importer's path, which does not import numba), and `errors` each joint's
error in cm and their mean over the evaluation joints.

numba is imported, and each pass compiled (once per machine, numba's cache), at its first
call, not with this module.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from kinlog.record.blueprint import SENSOR_RADIUS_FULL, SENSOR_RADIUS_MIN
from kinlog.record.layout import PresentPoints
from kinlog.session.placing import lazily_compiled

QUANTITIES = ("weight", "noise", "d2", "vote", "theta", "tracking_state")
"""The per-sensor quantities of `Derived.quantities`, in its order (`PER_SENSOR`)."""


class Derived(NamedTuple):
    """One chunk's per-sensor display arrays, sensor-major."""

    observed: np.ndarray
    """(S, n, J) bool: valid and finite."""
    radii: np.ndarray
    """(S, n, J) float32 each point's radius: its weight in the joint it was fused into (its
    mirror joint when the sensor was swapped)."""
    quantities: np.ndarray
    """(len(QUANTITIES), S, n, J) float64: weight, noise sd (cm, capped), d2, vote, theta
    (cm), tracking state."""
    capped: np.ndarray
    """(S, n, J) bool: the noise sd was above the display cap."""
    swapped: np.ndarray
    """(S, n) float64: 1 where the sensor's skeleton was mirrored."""
    shares: np.ndarray
    """(2, n, S) float64: the share of each sensor's observed joints capped, and
    discontinuous (NaN where the sensor observed none)."""


class Diagnostics(NamedTuple):
    """The primary method's intermediates the diagnostics show, (n, S, J) each but ``fast``
    (n, J)."""

    tracking: np.ndarray
    vote: np.ndarray
    fast: np.ndarray
    d2: np.ndarray
    theta: np.ndarray


_NONE = (np.zeros((0, 0, 0), np.uint8), np.zeros((0, 0, 0), np.int8), np.zeros((0, 0), bool),
         np.zeros((0, 0, 0)), np.zeros((0, 0, 0)))  # fmt: skip
"""`Diagnostics` placeholders for a recording without diagnostics (never read)."""


def derive(
    positions: np.ndarray,
    valid: np.ndarray,
    noise: np.ndarray,
    swapped: np.ndarray,
    mirror: np.ndarray,
    cap_cm: float,
    diagnostics: Diagnostics | None = None,
) -> Derived:
    """`Derived` of one chunk: ``positions`` (n, S, J, 3), ``valid`` and ``noise`` (n, S, J),
    ``swapped`` (n, S), the skeleton's left/right ``mirror`` permutation (J,) and ``cap_cm``,
    the noise sd's display cap. Without ``diagnostics`` only ``observed`` and the radii are
    derived (the other fields are empty)."""
    n, n_sensors, n_joints = noise.shape
    # the compiled loop checks no index: the shapes it relies on are checked here
    expected = {"positions": (n, n_sensors, n_joints, 3), "valid": noise.shape,
                "swapped": (n, n_sensors), "mirror": (n_joints,)}  # fmt: skip
    given = {"positions": positions, "valid": valid, "swapped": swapped, "mirror": mirror}
    if diagnostics is not None:
        per_observation = {q: noise.shape for q in ("tracking", "vote", "d2", "theta")}
        expected |= {"fast": (n, n_joints)} | per_observation
        given |= diagnostics._asdict()
    for name, array in given.items():
        if np.shape(array) != expected[name]:
            raise ValueError(f"derive: {name} is {np.shape(array)}, expected {expected[name]}")
    if n_joints and not 0 <= np.min(mirror) <= np.max(mirror) < n_joints:
        raise ValueError("derive: mirror names a joint outside the skeleton")
    shape = (n_sensors, n, n_joints) if diagnostics is not None else (0, 0, 0)
    out = Derived(
        np.empty((n_sensors, n, n_joints), dtype=np.bool_),
        np.empty((n_sensors, n, n_joints), dtype=np.float32),
        np.empty((len(QUANTITIES), *shape)),
        np.empty(shape, dtype=np.bool_),
        np.empty(shape[:2]),
        np.empty((2, shape[1], shape[0])),
    )
    inputs = diagnostics or Diagnostics(*_NONE)
    floats, flags = np.float64, np.bool_  # the kernel's types (the counts keep theirs)
    types = (floats, flags, floats, flags, None, None, flags, floats, floats)
    arrays = (positions, valid, noise, swapped, *inputs)
    _kernel(
        *(np.ascontiguousarray(a, dtype=t) for a, t in zip(arrays, types, strict=True)),
        np.ascontiguousarray(mirror, dtype=np.int64),
        float(cap_cm),
        SENSOR_RADIUS_MIN,
        SENSOR_RADIUS_FULL - SENSOR_RADIUS_MIN,
        diagnostics is not None,
        *out,
    )
    return out


def _derive(
    positions: np.ndarray,
    valid: np.ndarray,
    noise: np.ndarray,
    swapped: np.ndarray,
    tracking: np.ndarray,
    vote: np.ndarray,
    fast: np.ndarray,
    d2: np.ndarray,
    theta: np.ndarray,
    mirror: np.ndarray,
    cap_cm: float,
    radius_min: float,
    radius_span: float,
    diagnostics: bool,
    out_observed: np.ndarray,
    out_radii: np.ndarray,
    out_quantities: np.ndarray,
    out_capped: np.ndarray,
    out_swapped: np.ndarray,
    out_shares: np.ndarray,
) -> None:
    """`derive`'s pass, compiled by numba (nopython, nogil, cached on disk); each line is
    the numpy definition it replaces, element by element in the same order of operations."""
    n, n_sensors, n_joints = noise.shape
    weight = np.empty((n_sensors, n_joints))
    for i in range(n):
        for j in range(n_joints):  # observation_weights: inverse noise over its sum
            total = 0.0
            for s in range(n_sensors):
                v = noise[i, s, j]
                information = 1.0 / v if np.isfinite(v) and v > 0 else 0.0
                weight[s, j] = information
                total += information
            for s in range(n_sensors):
                if total > 0 and np.isfinite(noise[i, s, j]):
                    weight[s, j] = weight[s, j] / total
                else:
                    weight[s, j] = np.nan
        for s in range(n_sensors):
            mirrored = swapped[i, s]
            capped_count, discontinuous_count, seen = 0, 0, 0
            for j in range(n_joints):
                x, y, z = positions[i, s, j, 0], positions[i, s, j, 1], positions[i, s, j, 2]
                out_observed[s, i, j] = (
                    valid[i, s, j] and np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
                )
                # weight_radius of the weight of the joint this point was fused into
                w = weight[s, mirror[j]] if mirrored else weight[s, j]
                share = 0.0 if np.isnan(w) else min(max(w, 0.0), 1.0)
                out_radii[s, i, j] = np.float32(radius_min + radius_span * share)
                if not diagnostics:
                    continue
                v = noise[i, s, j]  # noise_sd_cm: sd in cm, capped for display
                sd = 100.0 * np.sqrt(v)
                capped = sd > cap_cm
                out_capped[s, i, j] = capped
                out_quantities[0, s, i, j] = weight[s, j]
                out_quantities[1, s, i, j] = cap_cm if capped else sd
                out_quantities[2, s, i, j] = d2[i, s, j]
                cast = np.float64(vote[i, s, j])
                out_quantities[3, s, i, j] = cast
                out_quantities[4, s, i, j] = 100.0 * theta[i, s, j]
                out_quantities[5, s, i, j] = np.float64(tracking[i, s, j])
                if capped:  # an infinite noise (gated out) is capped, and not seen
                    capped_count += 1
                if np.isfinite(v):
                    seen += 1
                    # discontinuous_observations: a cast vote against the joint's class
                    if cast != 0 and (cast > 0) != fast[i, j]:
                        discontinuous_count += 1
            if not diagnostics:
                continue
            out_swapped[s, i] = 1.0 if mirrored else 0.0
            if seen:
                out_shares[0, i, s] = capped_count / seen
                out_shares[1, i, s] = discontinuous_count / seen
            else:  # as numpy divides the counts: NaN for 0 / 0, infinity for k / 0
                out_shares[0, i, s] = np.inf if capped_count else np.nan
                out_shares[1, i, s] = np.nan  # nothing seen, nothing discontinuous


_kernel = lazily_compiled(_derive)


def compact(
    points: np.ndarray, present: np.ndarray | None = None, radii: np.ndarray | None = None
) -> PresentPoints:
    """`kinlog.record.layout.present_points` in one compiled pass, bit for bit: the points of
    ``points`` (n, J, 3) where ``present`` (n, J), or, without ``present``, where all three
    coordinates are finite (a fused estimate, the truth), with ``radii`` (n, J) when given.

    numpy took five passes and a temporary for each (flat indexes, counts, a take, a cast and
    one more take for the radii, plus the finiteness mask), about a sixth of the recorder's
    own work on the ~200 skeletons of a 10-minute recording. ``points`` may be strided (a
    sensor's slice of a chunk's (n, S, J, 3)): it is read in place, not copied first."""
    n, n_joints = points.shape[:2]
    if points.shape[2:] != (3,):
        raise ValueError(f"compact: points are {points.shape}, expected (frames, joints, 3)")
    for name, array in (("present", present), ("radii", radii)):
        if array is not None and np.shape(array) != (n, n_joints):
            raise ValueError(f"compact: {name} is {np.shape(array)}, expected {(n, n_joints)}")
    values, offsets, ids, sizes = _compact_kernel(
        np.asarray(points, dtype=np.float64),  # a sensor's strided slice too: read in place
        _NO_MASK if present is None else np.ascontiguousarray(present, dtype=np.bool_),
        present is not None,
        _NO_RADII if radii is None else np.ascontiguousarray(radii, dtype=np.float32),
        radii is not None,
    )
    return PresentPoints(values, offsets, ids, None if radii is None else sizes)


_NO_MASK, _NO_RADII = np.zeros((0, 0), np.bool_), np.zeros((0, 0), np.float32)
"""`compact`'s placeholders for an absent mask or radii (never read)."""


def _compact(
    points: np.ndarray,
    present: np.ndarray,
    use_present: bool,
    radii: np.ndarray,
    use_radii: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`compact`'s pass, compiled by numba: each kept point, its joint and radius written in
    row-major order into room for every point, the prefix they fill returned (one pass; a
    count first and a second pass was a third slower)."""
    n, n_joints = points.shape[0], points.shape[1]
    offsets = np.empty(n + 1, dtype=np.int32)
    offsets[0] = 0
    values = np.empty((n * n_joints, 3), dtype=np.float32)
    ids = np.empty(n * n_joints, dtype=np.uint16)
    sizes = np.empty(n * n_joints if use_radii else 0, dtype=np.float32)
    m = 0
    for i in range(n):
        for j in range(n_joints):
            x, y, z = points[i, j, 0], points[i, j, 1], points[i, j, 2]
            if use_present:
                kept = present[i, j]
            else:  # finite_xyz
                kept = np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
            if kept:
                values[m, 0] = np.float32(x)
                values[m, 1] = np.float32(y)
                values[m, 2] = np.float32(z)
                ids[m] = j
                if use_radii:
                    sizes[m] = radii[i, j]
                m += 1
        offsets[i + 1] = m
    return values[:m], offsets, ids[:m], sizes[:m]


_compact_kernel = lazily_compiled(_compact)


def errors(
    estimate: np.ndarray, truth: np.ndarray, evaluation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's error in cm, ``100 |estimate - truth|`` (n, J) (bit for bit what
    ``100 * np.linalg.norm(estimate - truth, axis=-1)`` gives), and the mean (n, 1) over the
    ``evaluation`` joints that have one (``np.nanmean``; summed in joint order, so within a
    few ulp of numpy's pairwise sum; NaN, quietly, for a frame with none), in one compiled
    pass instead of five numpy ones and their temporaries."""
    if estimate.shape != truth.shape or estimate.shape[2:] != (3,):
        raise ValueError(f"errors: estimate {estimate.shape} and truth {truth.shape} differ")
    evaluation = np.ascontiguousarray(evaluation, dtype=np.int64)
    if len(evaluation) and not 0 <= np.min(evaluation) <= np.max(evaluation) < truth.shape[1]:
        raise ValueError("errors: an evaluation joint outside the skeleton")
    return _errors_kernel(
        np.ascontiguousarray(estimate, dtype=np.float64),
        np.ascontiguousarray(truth, dtype=np.float64),
        evaluation,
    )


def _errors(
    estimate: np.ndarray, truth: np.ndarray, evaluation: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """`errors`' pass, compiled by numba."""
    n, n_joints = estimate.shape[0], estimate.shape[1]
    error_cm = np.empty((n, n_joints))
    mean = np.empty((n, 1))
    for i in range(n):
        for j in range(n_joints):
            x = estimate[i, j, 0] - truth[i, j, 0]
            y = estimate[i, j, 1] - truth[i, j, 1]
            z = estimate[i, j, 2] - truth[i, j, 2]
            error_cm[i, j] = 100.0 * np.sqrt(x * x + y * y + z * z)
        total, count = 0.0, 0
        for j in evaluation:
            if not np.isnan(error_cm[i, j]):
                total += error_cm[i, j]
                count += 1
        mean[i, 0] = total / count if count else np.nan
    return error_cm, mean


_errors_kernel = lazily_compiled(_errors)
