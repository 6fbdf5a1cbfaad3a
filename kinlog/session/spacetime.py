"""Clock shift and pose together: at which time shift are two Kinects' skeletons one rigid motion?

Two sensors that see one person give the same joints in two camera frames, but only when
their frames are paired at the right time: with a wrong clock offset, frames of different
moments are paired and no rigid transform explains them (unless the motion repeats). The
speed correlation of ``kinlog.session.clock`` finds offsets from a scalar signal, which
constant-speed gait and turning in place do not pin down; this module scores every shift by
the pose itself:

1. both sensors' frames go on slots of the grid period (slot 0 at the earlier first frame);
2. for each shift of sensor ``b`` by ``m`` slots (within ``max_shift_ns`` of the current
   pairing and leaving at least ``min_overlap`` of the sparser sensor's frames paired), a
   few frames of ``b`` spread over the session are paired with ``a``'s frame ``m`` slots
   on; one-frame rigid fits (Kabsch over the joints both track, also with ``b``'s left and
   right exchanged: a sensor seeing the back mirrors them) are hypotheses, and each is
   scored over more such pairs by the truncated cost ``mean min(r^2 / tau^2, 1)`` over
   joints (each frame in its better labelling); the shift's cost is its best hypothesis's;
3. the shifts are scanned every ``step`` slots with half the frames, then at every slot
   around the best local minima with all of them; `candidate_shifts` returns the lowest of
   those, best first, at least ``separation_ns`` apart.

The right shift pairs the same moments and its cost is the noise floor (0.2 on simulated
Kinect v2 at 3 m with ``tau`` = 10 cm); a repeating motion's aliases cost more as soon as
the repetitions differ (the simulator's tempo wanders by up to 20 %: 0.3 against 0.2). A
truly uniform motion (a constant-speed spin, a perfect circle at constant speed) makes a
time shift the same as a rotation about its axis, and several shifts cost the same: the
caller then refuses (`kinlog.session.calibration`).

Arrays in, arrays out: no session, no file I/O. Cost: ``(shifts / step) x 2 hypotheses x
evaluations x joints`` residuals, vectorised over chunks of shifts (about 0.2 s for two
30 s sensors).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SCAN_CHUNK = 32  # shifts scored at once: (chunk, 2 x hypotheses, evaluations, joints, 3)


@dataclass(frozen=True)
class ShiftScan:
    """The cost of every scanned shift of sensor ``b``'s clock (ns, added to its times)."""

    shifts_ns: np.ndarray  # (S,) int64, ascending
    cost: np.ndarray  # (S,) truncated pose cost, inf where not usable
    pairs: np.ndarray  # (S,) frames of b paired with a frame of a at that shift
    period_ns: float


def batched_kabsch(src: np.ndarray, dst: np.ndarray,
                   weight: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Rigid fits (no scale) of ``src`` onto ``dst`` (H, J, 3), joints weighted ``weight``
    (H, J; 0 = unused, the entries there may be anything finite): rotations (H, 3, 3) and
    translations (H, 3) minimising sum w ||R src + t - dst||^2."""
    w = weight[..., None]
    total = np.maximum(weight.sum(axis=1), 1e-12)[:, None]
    mean_src = (src * w).sum(axis=1) / total
    mean_dst = (dst * w).sum(axis=1) / total
    cov = np.einsum("hj,hji,hjk->hik", weight, src - mean_src[:, None], dst - mean_dst[:, None])
    u, _, vt = np.linalg.svd(cov)
    v, ut = vt.transpose(0, 2, 1), u.transpose(0, 2, 1)
    flip = np.ones((len(src), 3))
    flip[:, 2] = np.sign(np.linalg.det(v @ ut))  # a reflection is not a pose
    rotation = (v * flip[:, None, :]) @ ut
    return rotation, mean_dst - np.einsum("hij,hj->hi", rotation, mean_src)


def truncated_cost(residual2: np.ndarray, valid: np.ndarray, tau_m: float) -> np.ndarray:
    """Per frame (last axis: joints) the mean of ``min(r^2 / tau^2, 1)`` over valid joints;
    1 where none is valid. Bounded, so a wrong joint or a mirrored limb costs at most 1."""
    capped = np.where(valid, np.minimum(residual2 / (tau_m * tau_m), 1.0), 0.0)
    count = valid.sum(axis=-1)
    return np.where(count > 0, capped.sum(axis=-1) / np.maximum(count, 1), 1.0)


def _on_slots(times_ns: np.ndarray, origin_ns: int, period_ns: float,
              positions: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """Frames on slots ``round((t - origin) / period)`` (the first frame of a slot wins):
    positions (slots, J, 3) float32 (0 where absent) and tracked (slots, J)."""
    slot = np.round((times_ns - origin_ns) / period_ns).astype(np.int64)
    n = int(slot.max()) + 1 if len(slot) else 0
    pos = np.zeros((n, *positions.shape[1:]), np.float32)
    tracked = np.zeros((n, ok.shape[1]), bool)
    first = np.r_[True, np.diff(slot) != 0] if len(slot) else np.zeros(0, bool)
    pos[slot[first]] = np.nan_to_num(positions[first])
    tracked[slot[first]] = ok[first]
    return pos, tracked


def scan_shifts(
    a: tuple[np.ndarray, np.ndarray, np.ndarray],
    b: tuple[np.ndarray, np.ndarray, np.ndarray],
    period_ns: float,
    mirror: np.ndarray,
    *,
    tau_m: float = 0.10,
    max_shift_ns: float | None = None,
    min_joints: int = 5,
    min_overlap: float = 0.5,
    hypotheses: int = 6,
    evaluations: int = 48,
    step: int = 2,
    shortlist: int = 24,
) -> ShiftScan:
    """Score shifts of ``b``'s clock against ``a`` (module docstring). ``a``, ``b``: (times
    ns ascending, positions (F, J, 3) in the sensor's own frame, tracked (F, J) bool);
    ``mirror``: the joint permutation exchanging left and right. The coarse pass scores
    every ``step``-th shift with half the ``hypotheses`` and ``evaluations``; its
    ``shortlist`` best local minima are scored at every slot around them with all of them,
    and only those shifts get a finite cost."""
    times_a, pos_a, ok_a = a
    times_b, pos_b, ok_b = b
    empty = ShiftScan(np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), period_ns)
    if len(times_a) == 0 or len(times_b) == 0:
        return empty
    origin = int(min(times_a[0], times_b[0]))
    slots_a, tracked_a = _on_slots(times_a, origin, period_ns, pos_a, ok_a)
    slots_b, tracked_b = _on_slots(times_b, origin, period_ns, pos_b, ok_b)
    present_a = tracked_a.sum(axis=1) >= min_joints
    present_b = tracked_b.sum(axis=1) >= min_joints
    if not present_a.any() or not present_b.any():
        return empty
    # Shift m pairs b's slot n with a's slot n + m.
    low, high = -(len(slots_b) - 1), len(slots_a) - 1
    if max_shift_ns is not None:
        limit = int(max_shift_ns // period_ns)
        low, high = max(low, -limit), min(high, limit)
    if low > high:
        return empty
    size = 1 << int(np.ceil(np.log2(len(slots_a) + len(slots_b))))
    overlap = np.fft.irfft(np.fft.rfft(present_a.astype(float), size)
                           * np.conj(np.fft.rfft(present_b.astype(float), size)), size)  # fmt: skip
    shifts = np.arange(low, high + 1)
    pairs = np.rint(overlap[shifts % size]).astype(np.int64)
    need = max(min_overlap * min(present_a.sum(), present_b.sum()), 2)
    cost = np.full(len(shifts), np.inf)
    frames_b = np.flatnonzero(present_b)
    usable = pairs >= need
    # Coarse: every ``step`` slots with half the frames; then the shortlisted minima's
    # neighbourhoods at every slot with all of them (only those costs are returned).
    light = _context(slots_a, tracked_a, slots_b, tracked_b, mirror, frames_b,
                     max(hypotheses // 2, 2), max(evaluations // 2, 16), tau_m, min_joints)
    full = _context(slots_a, tracked_a, slots_b, tracked_b, mirror, frames_b, hypotheses,
                    evaluations, tau_m, min_joints)  # fmt: skip
    coarse = np.full(len(shifts), np.inf)
    tried = np.flatnonzero(usable)[:: max(step, 1)]
    coarse[tried] = _score(shifts[tried], light)
    for best in _local_minima(coarse, shortlist, max(2 * step, 1)):
        around = np.arange(max(best - step, 0), min(best + step + 1, len(shifts)))
        around = around[usable[around] & ~np.isfinite(cost[around])]
        if len(around):
            cost[around] = _score(shifts[around], full)
    return ShiftScan((shifts * period_ns).round().astype(np.int64), cost, pairs, period_ns)


_Context = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                 np.ndarray, float, int]


def _context(slots_a: np.ndarray, tracked_a: np.ndarray, slots_b: np.ndarray,
             tracked_b: np.ndarray, mirror: np.ndarray, frames_b: np.ndarray, hypotheses: int,
             evaluations: int, tau_m: float, min_joints: int) -> _Context:  # fmt: skip
    """What `_score` needs: the slots, and b's evaluation and hypothesis frames spread
    evenly over its present frames."""
    evaluate = frames_b[np.linspace(0, len(frames_b) - 1, min(evaluations, len(frames_b)))
                        .astype(int)]  # fmt: skip
    hypothesis = frames_b[np.linspace(0, len(frames_b) - 1, min(hypotheses, len(frames_b)) + 2)
                          .astype(int)[1:-1]]  # fmt: skip
    if len(hypothesis) == 0:
        hypothesis = frames_b[:1]
    return (slots_a, tracked_a, slots_b, tracked_b, mirror, evaluate, hypothesis, tau_m,
            min_joints)  # fmt: skip


def _score(shifts: np.ndarray, context: _Context) -> np.ndarray:
    """The cost of each shift (slots): best one-frame hypothesis, mirror-aware."""
    slots_a, tracked_a, slots_b, tracked_b, mirror, evaluate, hypothesis, tau, min_joints = context
    out = np.full(len(shifts), np.inf)
    n_a = len(slots_a)
    for start in range(0, len(shifts), SCAN_CHUNK):
        chunk = shifts[start : start + SCAN_CHUNK]
        # Hypotheses: (chunk, H) pairs, each as labelled and mirrored.
        at = hypothesis[None, :] + chunk[:, None]
        inside = (at >= 0) & (at < n_a)
        at = np.clip(at, 0, n_a - 1)
        dst = slots_a[at].astype(np.float64)
        src = slots_b[hypothesis].astype(np.float64)
        ok_dst = tracked_a[at] & inside[..., None]
        ok_src = tracked_b[hypothesis]
        both = np.concatenate([ok_dst & ok_src[None], ok_dst & ok_src[None][..., mirror]], axis=1)
        src2 = np.broadcast_to(np.concatenate([src, src[:, mirror]])[None],
                               (len(chunk), 2 * len(hypothesis), *src.shape[1:]))  # fmt: skip
        dst2 = np.concatenate([dst, dst], axis=1)
        weight = (both & (both.sum(axis=2, keepdims=True) >= min_joints)).astype(np.float64)
        flat = (len(chunk) * 2 * len(hypothesis), *src.shape[1:])
        rotation, translation = batched_kabsch(src2.reshape(flat), dst2.reshape(flat),
                                               weight.reshape(flat[:2]))  # fmt: skip
        valid_h = weight.reshape(flat[:2]).sum(axis=1) >= min_joints
        rotation = rotation.reshape(len(chunk), -1, 3, 3).astype(np.float32)
        translation = translation.reshape(len(chunk), -1, 3).astype(np.float32)
        # Evaluations: (chunk, E) pairs, scored under every hypothesis of the shift.
        at = evaluate[None, :] + chunk[:, None]
        inside = (at >= 0) & (at < n_a)
        at = np.clip(at, 0, n_a - 1)
        target = slots_a[at]  # (C, E, J, 3)
        ok_target = tracked_a[at] & inside[..., None]
        per_frame = []
        for labels in (np.arange(slots_b.shape[1]), mirror):
            seen = slots_b[evaluate][:, labels]  # (E, J, 3)
            ok = ok_target & tracked_b[evaluate][:, labels][None]  # (C, E, J)
            moved = seen.reshape(1, 1, -1, 3) @ rotation.transpose(0, 1, 3, 2)
            diff = (moved.reshape(*rotation.shape[:2], *seen.shape)
                    + translation[:, :, None, None] - target[:, None])  # fmt: skip
            r2 = np.einsum("chejk,chejk->chej", diff, diff)
            per_frame.append(truncated_cost(r2, ok[:, None], tau))
        frame_cost = np.minimum(per_frame[0], per_frame[1])  # (C, 2H, E)
        counted = (ok_target.sum(axis=2) >= min_joints)[:, None, :]
        n = counted.sum(axis=2)
        mean = np.where(counted, frame_cost, 0.0).sum(axis=2) / np.maximum(n, 1)
        mean = np.where(valid_h.reshape(len(chunk), -1) & (n >= 2), mean, np.inf)
        out[start : start + len(chunk)] = mean.min(axis=1)
    return out


def _local_minima(cost: np.ndarray, count: int, separation: int) -> list[int]:
    """Indices of up to ``count`` finite local minima of ``cost``, lowest first, each at
    least ``separation`` indices from the lower ones (inf entries are skipped over)."""
    finite = np.flatnonzero(np.isfinite(cost))
    if not len(finite):
        return []
    values = cost[finite]
    lower_left = np.r_[True, values[1:] <= values[:-1]]
    lower_right = np.r_[values[:-1] <= values[1:], True]
    minima = finite[lower_left & lower_right]
    out: list[int] = []
    for index in minima[np.argsort(cost[minima], kind="stable")]:
        if all(abs(int(index) - o) >= separation for o in out):
            out.append(int(index))
        if len(out) == count:
            break
    return out


def candidate_shifts(scan: ShiftScan, count: int = 4,
                     separation_ns: float = 500_000_000) -> list[int]:  # fmt: skip
    """The ``count`` best shifts (ns) of a scan, lowest cost first, each a local minimum at
    least ``separation_ns`` from the better ones."""
    separation = max(int(separation_ns // scan.period_ns), 1) if scan.period_ns else 1
    return [int(scan.shifts_ns[i]) for i in _local_minima(scan.cost, count, separation)]
