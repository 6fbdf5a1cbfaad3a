"""The fused skeleton as a BVH file: a Kinect v2 hierarchy animated by joint rotations.

BVH stores a hierarchy of constant bone offsets and, per frame, the root's position and every
joint's rotation; tools (Blender, MotionBuilder, game engines) retarget from it. kinlog's
fused skeleton is positions only, with bone lengths that vary a little from frame to frame
(each Kinect's noise), so the export has to choose:

- **Hierarchy**: the Kinect v2 tree (SpineBase the root; an Azure-only session's k4abt
  skeleton is mapped onto it through ``AZURE_TO_KINECT_V2``), joint names as the Kinect SDK
  spells them. The leaves (Head, HandTip*, Thumb*, Foot*) are joints with an End Site
  :data:`END_SITE_M` beyond them along their bone, so reading the file back gives every one
  of the 25 joints by name. Channels: the root ``Xposition Yposition Zposition Zrotation
  Xrotation Yrotation``, every other joint ``Zrotation Xrotation Yrotation`` (R = Rz Rx Ry,
  the common BVH order); values in **centimetres** and degrees.
- **Rest offsets**: each bone's median length over the frames where both its ends are fused
  from observations, along a T-pose direction (:data:`REST_DIRECTIONS`: spine up, arms out
  along x, legs down, feet forward along z; the figure faces +z, its left is +x).
- **Rotations** solved from the fused positions, parents first, from the positions forward
  kinematics has already reached (so errors do not pile up along a chain): a joint with one
  child turns by the smallest rotation (no twist) that points its child's bone at the fused
  child; a joint with several children (SpineBase, SpineShoulder, the wrists) takes the
  rotation that best fits all its children's bones (Kabsch); a leaf keeps its parent's
  orientation. A one-child joint's twist about its bone is not in the positions: where the
  reference Kinect has joint orientations that follow the bone to the child (the Azure
  Kinect's k4abt orientations do: x along the bone; checked on the data, joint by joint),
  the joint starts from the sensed orientation (times a constant offset, their mean
  difference from the twist-free solution) before it is swung onto its child, so the BVH
  carries the sensor's twist and the positions do not change. Otherwise no twist (the
  smallest rotation from the parent).
- **Frame**: y up on the floor (``Session.floor()``, see ``kinlog.io.frames``); without a
  floor, the reference camera's frame turned y up, and the report's notes say so.
- **Rate**: one BVH frame per fusion grid frame, ``Frame Time`` = 1 / grid rate.
- **Gaps**: a fused joint that is NaN in some frames (never observed until then, or lost) is
  interpolated linearly between its nearest observed frames and held constant before its first
  and after its last; a joint never observed at all is put at its rest offset from its parent.
  The report counts the filled values per joint.

Accuracy: reading the file back gives each joint within the sum, along its chain from the
root, of how far that frame's fused bone lengths differ from the BVH's constant ones, plus the
fit residual of the branch joints above it (their children cannot all be hit by one rotation
when the angles between them vary). ``export_bvh`` reports the read-back error it computed
(``error_mm``: median, 95th percentile and maximum over joints and frames).
"""

from __future__ import annotations

import io
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np

from converters.arrow_file import atomic_path
from converters.errors import ConversionError
from converters.schema import orientations_array, take_rows
from converters.skeletons import KINECT_V2, joint_map
from fusion import FusionConfig
from kinlog.errors import KinlogError
from kinlog.io.frames import output_frame
from kinlog.session.directory import Session
from kinlog.session.sync import SyncPlan

CM_PER_M = 100.0
END_SITE_M = 0.05
"""Length of a leaf joint's End Site, m (BVH needs one; it carries no data)."""
SOLVE_FRAMES = 2048
"""Frames solved and written per chunk."""
TWIST_ALIGNMENT = 0.9
"""|cos| of the angle between a sensed orientation axis and the joint's bone to its child in
the median frame, above which the orientation is taken to follow that bone."""
TWIST_MIN_FRAMES = 10
"""Frames with a sensed orientation a joint needs before its twist is taken from them."""
PROCRUSTES_ROUNDS = 4
"""Rounds of the mean-shape fit of a branch joint's children (it converges in two or three)."""
DEFAULT_BONE_M = 0.1
"""Length of a bone never observed with both ends, m."""
ROOT = "SpineBase"
ROOT_CHANNELS = ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation")
JOINT_CHANNELS = ("Zrotation", "Xrotation", "Yrotation")

_UP, _DOWN, _FORWARD = (0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, 1.0)
REST_DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "SpineMid": _UP, "SpineShoulder": _UP, "Neck": _UP, "Head": _UP,
    "ShoulderLeft": (1.0, 0.0, 0.0), "ElbowLeft": (1.0, 0.0, 0.0), "WristLeft": (1.0, 0.0, 0.0),
    "HandLeft": (1.0, 0.0, 0.0), "HandTipLeft": (1.0, 0.0, 0.0), "ThumbLeft": (0.7, 0.0, 0.7),
    "HipLeft": (0.9, -0.44, 0.0), "KneeLeft": _DOWN, "AnkleLeft": _DOWN, "FootLeft": _FORWARD,
}  # fmt: skip
"""Direction of each joint's bone from its parent in the rest pose (left side; the right
mirrors x)."""


def _rest_direction(joint: str) -> np.ndarray:
    if joint in REST_DIRECTIONS:
        d = np.array(REST_DIRECTIONS[joint])
    else:
        d = np.array(REST_DIRECTIONS[joint.replace("Right", "Left")]) * (-1.0, 1.0, 1.0)
    return d / np.linalg.norm(d)


def kinect_v2_tree() -> tuple[list[str], list[int]]:
    """The Kinect v2 joints in BVH order (depth first from SpineBase, children in bone order)
    and each one's parent index in that order (-1 for the root)."""
    children: dict[str, list[str]] = {}
    for parent, child in KINECT_V2.bone_names():
        children.setdefault(parent, []).append(child)
    order: list[str] = []
    parents: list[int] = []

    def visit(joint: str, parent: int) -> None:
        index = len(order)
        order.append(joint)
        parents.append(parent)
        for child in children.get(joint, []):
            visit(child, index)

    visit(ROOT, -1)
    return order, parents


# --- rotations, vectorised over frames ---


def swing(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F, 3, 3) smallest rotations turning directions ``a`` (F, 3) onto ``b`` (F, 3);
    identity where either is zero, a half turn about a perpendicular axis where opposite."""
    na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    ok = (na > 1e-12) & (nb > 1e-12)
    ua = np.where(ok[:, None], a / np.where(ok, na, 1)[:, None], (1.0, 0.0, 0.0))
    ub = np.where(ok[:, None], b / np.where(ok, nb, 1)[:, None], (1.0, 0.0, 0.0))
    v = np.cross(ua, ub)
    c = np.einsum("fi,fi->f", ua, ub)
    k = np.zeros((len(a), 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -v[:, 2], v[:, 1], -v[:, 0]
    k -= np.transpose(k, (0, 2, 1))
    opposite = c < -1 + 1e-9
    scale = np.where(opposite, 0.0, 1.0 / np.where(opposite, 1.0, 1.0 + c))
    out = np.eye(3) + k + (k @ k) * scale[:, None, None]
    if opposite.any():  # half turn about an axis perpendicular to a
        seed = np.where(np.abs(ua[opposite, :1]) < 0.9, (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
        axis = np.cross(ua[opposite], seed)
        axis /= np.linalg.norm(axis, axis=1, keepdims=True)
        out[opposite] = 2 * axis[:, :, None] * axis[:, None, :] - np.eye(3)
    out[~ok] = np.eye(3)
    return out


def kabsch(rest: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations R minimising sum_c |R rest[c] - targets[:, c]|^2: ``rest`` (C, 3),
    ``targets`` (F, C, 3)."""
    h = np.einsum("ci,fcj->fij", rest, targets)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(np.transpose(vt, (0, 2, 1)) @ np.transpose(u, (0, 2, 1))))
    fix = np.ones((len(targets), 3))
    fix[:, 2] = np.where(d == 0, 1.0, d)
    return np.transpose(vt, (0, 2, 1)) @ (fix[:, :, None] * np.transpose(u, (0, 2, 1)))


def euler_zxy(rotations: np.ndarray) -> np.ndarray:
    """(F, 3) angles (z, x, y) in degrees with R = Rz(z) Rx(x) Ry(y), unwrapped over frames
    so a joint turning past 180 degrees does not jump by 360."""
    r = rotations
    x = np.arcsin(np.clip(r[:, 2, 1], -1.0, 1.0))
    gimbal = np.abs(r[:, 2, 1]) > 1 - 1e-9
    z = np.where(gimbal, np.arctan2(r[:, 1, 0], r[:, 0, 0]), np.arctan2(-r[:, 0, 1], r[:, 1, 1]))
    y = np.where(gimbal, 0.0, np.arctan2(-r[:, 2, 0], r[:, 2, 2]))
    return np.degrees(np.unwrap(np.stack([z, x, y], axis=1), axis=0))


def fill_gaps(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``points`` (F, J, 3) with NaN joints filled per joint: linear between the nearest
    frames that have it, held before the first and after the last. Returns the filled points
    and (J,) how many frames were filled; a joint with no frame at all stays NaN."""
    out = points.copy()
    filled = np.zeros(points.shape[1], dtype=np.int64)
    frames = np.arange(len(points))
    for j in range(points.shape[1]):
        have = np.isfinite(points[:, j]).all(axis=1)
        if have.all() or not have.any():
            continue
        filled[j] = int((~have).sum())
        for axis in range(3):
            out[:, j, axis] = np.interp(frames, frames[have], points[have, j, axis])
    return out, filled


# --- the hierarchy and the motion ---


class BvhSkeleton:
    """The Kinect v2 hierarchy with rest offsets (m), and the motion solved for it."""

    def __init__(self, lengths: dict[str, float], points: np.ndarray | None = None) -> None:
        self.joints, self.parents = kinect_v2_tree()
        self.children = [[c for c, p in enumerate(self.parents) if p == j]
                         for j in range(len(self.joints))]  # fmt: skip
        self.offsets = np.zeros((len(self.joints), 3))
        for j, name in enumerate(self.joints):
            if self.parents[j] >= 0:
                self.offsets[j] = _rest_direction(name) * lengths[name]
        if points is not None:
            for j, kids in enumerate(self.children):
                if len(kids) > 1:
                    self.offsets[kids] = self._mean_shape(j, kids, points)

    def _mean_shape(self, j: int, kids: list[int], points: np.ndarray) -> np.ndarray:
        """Rest offsets of a branch joint's children: the shape they make in the data
        (generalised Procrustes mean of the child bones over the frames that show them all,
        each bone at its rest length), turned to lie closest to the T-pose offsets. One
        rotation can then hit all the children wherever the data hold that shape."""
        rest = self.offsets[kids]
        vectors = points[:, kids] - points[:, j, None]
        vectors = vectors[np.isfinite(vectors).all(axis=(1, 2))]
        if len(vectors) == 0:
            return rest
        lengths = np.linalg.norm(rest, axis=1, keepdims=True)
        shape = rest
        for _ in range(PROCRUSTES_ROUNDS):
            turns = kabsch(shape, vectors)  # (F, 3, 3): shape -> each frame
            mean = np.einsum("fji,fcj->ci", turns, vectors) / len(vectors)  # frames back
            shape = mean / np.linalg.norm(mean, axis=1, keepdims=True) * lengths
        return shape @ kabsch(shape, rest[None])[0].T

    def solve(
        self,
        points: np.ndarray,
        sensed: np.ndarray | None = None,
        twist: dict[int, np.ndarray] | None = None,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """For ``points`` (F, J, 3) in tree order with no NaN: the root positions (F, 3), local
        rotations (F, J, 3, 3), the positions forward kinematics gives (F, J, 3) and the
        global rotations (F, J, 3, 3).

        ``sensed`` (F, J, 3, 3) are a sensor's joint orientations in the same frame (NaN where
        none) and ``twist`` maps a one-child joint to the constant rotation C that turns its
        sensed orientation into its BVH one: there the joint starts from ``sensed @ C``
        (which carries the bone's twist) and is swung onto its child as usual, so the
        positions are the same with or without it."""
        n = len(points)
        glob = np.empty((n, len(self.joints), 3, 3))
        local = np.empty_like(glob)
        fk = np.empty_like(points)
        for j, parent in enumerate(self.parents):
            base = np.broadcast_to(np.eye(3), (n, 3, 3)) if parent < 0 else glob[:, parent]
            fk[:, j] = points[:, j] if parent < 0 else (
                fk[:, parent] + base @ self.offsets[j])  # fmt: skip
            kids = self.children[j]
            if not kids:
                glob[:, j] = base
            elif len(kids) == 1:
                c = kids[0]
                start = np.array(base)
                if sensed is not None and twist is not None and j in twist:
                    have = np.isfinite(sensed[:, j]).all(axis=(1, 2))
                    start[have] = sensed[have, j] @ twist[j]
                glob[:, j] = swing(start @ self.offsets[c], points[:, c] - fk[:, j]) @ start
            else:
                glob[:, j] = kabsch(self.offsets[kids], points[:, kids] - fk[:, j, None])
            local[:, j] = np.transpose(base, (0, 2, 1)) @ glob[:, j]
        return fk[:, 0], local, fk, glob

    def hierarchy_text(self) -> str:
        """The HIERARCHY section, offsets in cm."""
        out = io.StringIO()
        out.write("HIERARCHY\n")

        def visit(j: int, depth: int) -> None:
            pad = "\t" * depth
            name = self.joints[j]
            keyword = "ROOT" if self.parents[j] < 0 else "JOINT"
            channels = ROOT_CHANNELS if self.parents[j] < 0 else JOINT_CHANNELS
            offset = self.offsets[j] * CM_PER_M
            out.write(f"{pad}{keyword} {name}\n{pad}{{\n")
            out.write(f"{pad}\tOFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}\n")
            out.write(f"{pad}\tCHANNELS {len(channels)} {' '.join(channels)}\n")
            for c in self.children[j]:
                visit(c, depth + 1)
            if not self.children[j]:
                end = _rest_direction(name) * END_SITE_M * CM_PER_M
                out.write(f"{pad}\tEnd Site\n{pad}\t{{\n"
                          f"{pad}\t\tOFFSET {end[0]:.6f} {end[1]:.6f} {end[2]:.6f}\n"
                          f"{pad}\t}}\n")  # fmt: skip
            out.write(f"{pad}}}\n")

        visit(0, 0)
        return out.getvalue()


def median_lengths(points: np.ndarray, joints: list[str], parents: list[int]) -> dict[str, float]:
    """Per joint (not the root), the median length (m) of its bone from its parent over the
    frames where both ends are finite; :data:`DEFAULT_BONE_M` where there is none."""
    lengths = {}
    for j, parent in enumerate(parents):
        if parent < 0:
            continue
        bone = np.linalg.norm(points[:, j] - points[:, parent], axis=1)
        bone = bone[np.isfinite(bone)]
        lengths[joints[j]] = float(np.median(bone)) if len(bone) else DEFAULT_BONE_M
    return lengths


def _fused_kinect_v2(session: Session, method: str, config: FusionConfig | None,
                     ) -> tuple[np.ndarray, SyncPlan]:  # fmt: skip
    """The fused positions (F, 25, 3) in the global frame, Kinect v2 joints in KINECT_V2
    order (an Azure-only session's through the joint map), and the sync plan."""
    plan = session.plan()
    if plan.grid.frames == 0:
        raise KinlogError(f"{session.directory}: no frames to export")
    columns = joint_map(session.skeleton, KINECT_V2)
    points = np.concatenate([block.arrays[method].position[:, columns]
                             for block in session.run(method, config, plan)])  # fmt: skip
    return points.astype(np.float64), plan


def quaternion_matrices(q: np.ndarray) -> np.ndarray:
    """(..., 3, 3) rotation matrices of unit quaternions (..., 4) in (w, x, y, z) order, as
    kinlog stores orientations; NaN (or an all-zero quaternion) in, NaN out."""
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)  # fmt: skip


def sensed_orientations(
    session: Session, plan: SyncPlan, to_frame: np.ndarray, order: list[str]
) -> np.ndarray | None:
    """The reference Kinect's joint orientations on the grid as rotations (F, J, 3, 3) in the
    export's frame (``to_frame`` @ its ``to_global``), joints in BVH ``order``; NaN where the
    reference has no row or no orientation; None when its stream has no orientations."""
    spec = session.manifest.source(session.manifest.reference)
    meta, table = session.source(spec.name)
    if "orientations" not in table.schema.names:
        return None
    rows = plan.rows[session.reference_index]
    present = rows >= 0
    source_of_fused = joint_map(meta.skeleton, session.skeleton)
    columns = source_of_fused[joint_map(session.skeleton, KINECT_V2)]  # per Kinect v2 joint
    columns = columns[[KINECT_V2.index(j) for j in order]]
    quats = np.full((len(rows), len(order), 4), np.nan)
    if present.any():
        quats[present] = orientations_array(take_rows(table, rows[present]))[:, columns]
    turn = to_frame[:3, :3] @ spec.to_global[:3, :3]
    return turn @ quaternion_matrices(quats)


def twist_offsets(
    skeleton: BvhSkeleton, points: np.ndarray, sensed: np.ndarray
) -> dict[int, np.ndarray]:
    """For each one-child joint whose sensed orientation follows its bone to the child (one
    of its axes within :data:`TWIST_ALIGNMENT` of the bone in the median frame, the k4abt
    convention: x along the bone), the constant rotation C from the sensed orientation to the
    swing-only BVH one (their chordal mean over the frames that have both), so the BVH
    joint carries the sensor's twist. Joints whose orientation describes another bone (the
    Kinect v2 SDK's: the bone from the parent) are left out."""
    *_, glob = skeleton.solve(points)
    out = {}
    for j, kids in enumerate(skeleton.children):
        if len(kids) != 1 or skeleton.parents[j] < 0:
            continue
        have = np.isfinite(sensed[:, j]).all(axis=(1, 2)) & np.isfinite(points[:, kids[0]]).all(
            axis=1
        )
        if have.sum() < TWIST_MIN_FRAMES:
            continue
        bone = points[have, kids[0]] - points[have, j]
        bone /= np.linalg.norm(bone, axis=1, keepdims=True)
        alignment = np.abs(np.median(np.einsum("fia,fi->fa", sensed[have, j], bone), axis=0))
        if alignment.max() < TWIST_ALIGNMENT:
            continue
        mean = np.einsum("fji,fjk->ik", sensed[have, j], glob[have, j])  # sum of R_s^T G
        u, _, vt = np.linalg.svd(mean)
        fix = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt))])
        out[j] = u @ fix @ vt
    return out


def export_bvh(
    session: Session,
    path: Path,
    method: str = "default",
    config: FusionConfig | None = None,
    frame: str = "lab",
    twist: bool = True,
) -> dict[str, object]:
    """Write the fused skeleton of ``method`` as a BVH file (see the module docstring);
    returns the report ``kinlog export --json`` prints. ``twist``: take the bones' twist
    from the reference Kinect's joint orientations where it has them."""
    points, plan = _fused_kinect_v2(session, method, config)
    rate_hz = plan.grid.rate_hz
    where = output_frame(session, frame, z_up=False)
    points = where.apply(points)
    order, parents = kinect_v2_tree()
    points = points[:, [KINECT_V2.index(j) for j in order]]  # tree order
    lengths = median_lengths(points, order, parents)
    filled_points, filled = fill_gaps(points)
    skeleton = BvhSkeleton(lengths, points)
    never = [order[j] for j in range(len(order)) if np.isnan(filled_points[:, j]).all()]
    for j in range(len(order)):  # never observed: at the rest offset from its parent
        if order[j] in never:
            filled_points[:, j] = (
                filled_points[:, parents[j]] + skeleton.offsets[j] if parents[j] >= 0 else 0.0
            )
    sensed = sensed_orientations(session, plan, where.transform, order) if twist else None
    offsets = {} if sensed is None else twist_offsets(skeleton, filled_points, sensed)
    errors: list[np.ndarray] = []

    def motion() -> Iterator[np.ndarray]:
        """The MOTION values a chunk of frames at a time (bounded memory: the rotations of a
        chunk are 3.6 kB a frame), each chunk's angles unwrapped onto the previous one's."""
        last: np.ndarray | None = None
        for start in range(0, len(points), SOLVE_FRAMES):
            chunk = slice(start, start + SOLVE_FRAMES)
            root, local, fk, _ = skeleton.solve(
                filled_points[chunk], None if sensed is None else sensed[chunk], offsets
            )
            angles = np.stack([euler_zxy(local[:, j]) for j in range(len(order))], axis=1)
            if last is not None:  # whole turns (360 deg) that bring it next to the last frame
                angles -= 360.0 * np.round((angles[0] - last) / 360.0)
            last = angles[-1]
            seen = np.isfinite(points[chunk]).all(axis=2)
            errors.append(np.linalg.norm(fk - filled_points[chunk], axis=2)[seen] * 1000)
            yield np.concatenate([root * CM_PER_M, angles.reshape(len(root), -1)], axis=1)

    _write_bvh(path, skeleton, motion(), len(points), rate_hz)
    error = np.concatenate(errors)
    notes = [where.note]
    if offsets:
        notes.append("twist from the reference Kinect's orientations: "
                     + ", ".join(order[j] for j in sorted(offsets)))  # fmt: skip
    if never:
        notes.append(f"never observed, put at their rest offsets: {', '.join(never)}")
    if filled.any():
        notes.append("NaN joints interpolated between their nearest observed frames "
                     "(held at the ends)")  # fmt: skip
    return {
        "path": str(path),
        "frames": len(points),
        "rate_hz": rate_hz,
        "units": "cm",
        "joints": order,
        "bone_lengths_m": {k: round(v, 6) for k, v in lengths.items()},
        "filled": {order[j]: int(n) for j, n in enumerate(filled) if n},
        "twist_from_orientations": [order[j] for j in sorted(offsets)],
        "error_mm": {
            "median": float(np.median(error)) if error.size else 0.0,
            "p95": float(np.percentile(error, 95)) if error.size else 0.0,
            "max": float(error.max()) if error.size else 0.0,
        },
        "notes": notes,
        **where.to_dict(),
    }


def _write_bvh(path: Path, skeleton: BvhSkeleton, chunks: Iterable[np.ndarray], n_frames: int,
               rate_hz: float) -> None:  # fmt: skip
    """HIERARCHY and MOTION (``chunks`` of (frames, channels) values), written atomically; a
    line per frame."""
    try:
        with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8", newline="\n") as fh:
            fh.write(skeleton.hierarchy_text())
            fh.write(f"MOTION\nFrames: {n_frames}\nFrame Time: {1.0 / rate_hz:.12f}\n")
            for values in chunks:
                rows = np.char.mod("%.6f", values)
                fh.writelines(" ".join(row) + "\n" for row in rows.tolist())
    except OSError as err:
        raise ConversionError(path, f"cannot write: {err.strerror or err}") from err
