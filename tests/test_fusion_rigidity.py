"""The fused skeleton stays a body on the real dual Azure take (issue #18): every bone's length
varies less than in either sensor's own skeleton, the fused joints jitter less, and joints
only predicted keep to their bone length.

No mocap there: the checks are the physical invariants of a rigid body. The two sensors'
k4abt skeletons are each nearly rigid (it fits a body model) but disagree on where the
joints are, the hands most; fusing joint by joint mixes the two fits, so without the
bone-length projection the fused bones vary more than either sensor's (0.61 cm against 0.52
and 0.50 cm on average)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import kinlog
from converters.skeletons import AZURE_KINECT
from fusion import FrameBlock
from kinlog.evaluate.metrics import second_difference
from kinlog.io.outputs import fused_tracking
from kinlog.session.calibration import calibrate_sensors
from kinlog.session.directory import Session, create_session

BONES = np.array(AZURE_KINECT.bones)
HANDS = [i for i, (_, child) in enumerate(BONES) if "HAND" in AZURE_KINECT.joints[child]
         or "THUMB" in AZURE_KINECT.joints[child]]  # fmt: skip
BLANKED = [AZURE_KINECT.index(n) for n in ("WRIST_RIGHT", "HAND_RIGHT", "HANDTIP_RIGHT",
                                           "THUMB_RIGHT")]  # fmt: skip


@pytest.fixture(scope="module")
def session(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Session:
    """The real dual Azure pair as a session, the sub calibrated to the master by kinlog."""
    folder = shared_data / "azure-dual"
    session = create_session(
        tmp_path_factory.mktemp("rigid") / "session",
        [("master", folder / "set01_master_positions_3d.csv"),
         ("sub", folder / "set01_sub_positions_3d.csv")],
    )  # fmt: skip
    outcome = calibrate_sensors(session)
    assert outcome["sub"].status == "calibrated", outcome["sub"].reason
    return session


def bone_std_cm(positions: np.ndarray, usable: np.ndarray) -> np.ndarray:
    """(B,) std of each bone's length over the frames both its joints are ``usable``, cm."""
    parents, children = BONES.T
    lengths = np.linalg.norm(positions[:, children] - positions[:, parents], axis=-1)
    both = usable[:, children] & usable[:, parents]
    return np.array([100 * lengths[both[:, b], b].std() for b in range(len(BONES))])


def jitter(times_ns: np.ndarray, positions: np.ndarray, usable: np.ndarray) -> float:
    """Mean norm of the joints' accelerations (three-point second difference) over the
    triples of consecutive frames in which the joint is usable, m/s^2."""
    acceleration = second_difference(times_ns, np.where(usable[..., None], positions, np.nan))
    return float(np.nanmean(np.linalg.norm(acceleration, axis=-1)))


def sensor_frames(session: Session) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """Grid times (n,), each sensor's positions in the global frame (n, S, J, 3) and
    whether tracked (state 2; n, S, J), and the frame groups themselves."""
    groups = list(session.frames(calibrated_only=True))
    times = np.array([g.t_ns for g in groups])
    positions = np.stack([g.positions for g in groups])
    tracked = np.stack([g.valid & (g.tracking_state >= 2) for g in groups])
    return times, positions, tracked, groups


def test_the_fused_skeleton_is_more_rigid_and_smoother_than_either_sensors(
    session: Session,
) -> None:
    """Every bone, hands included, over every frame the fused stream marks usable (tracking
    state 2 fused, and also counting 1 predicted): its length's std below either sensor's
    own (tracked frames); the fused jitter below either sensor's."""
    times, positions, tracked, _ = sensor_frames(session)
    stream = kinlog.open_session(session.directory).fuse("default")  # what `fuse` writes
    fused, state = stream.position, stream.tracking_state
    np.testing.assert_array_equal(stream.t_ns, times)
    own = np.stack([bone_std_cm(positions[:, s], tracked[:, s]) for s in range(2)])
    assert (state == 2).mean() > 0.95  # nearly every joint fused, so the test covers them
    for usable in (state == 2, state >= 1):
        fused_std = bone_std_cm(fused, usable)
        assert (fused_std < own.min(axis=0)).all(), (fused_std, own)
        assert fused_std.mean() < own.mean(axis=1).min()
        assert fused_std[HANDS].mean() < own[:, HANDS].mean(axis=1).min()
    own_jitter = [jitter(times, positions[:, s], tracked[:, s]) for s in range(2)]
    assert jitter(times, fused, state == 2) < min(own_jitter)


def test_joints_only_predicted_stay_near_their_bone_length(session: Session) -> None:
    """The right wrist and hand of both sensors blanked for a second: the fused stream
    predicts them for the coasting horizon (state 1), each within 1.5 times its bone's
    median length from its parent (the median over the fused frames), then drops them
    (NaN, state 0) until they are seen again."""
    _, _, _, groups = sensor_frames(session)
    for group in groups[400:430]:
        group.valid[:, BLANKED] = False
        group.positions[:, BLANKED] = np.nan
    out = session.method("default").run_block(FrameBlock.from_groups(groups))
    state = fused_tracking(out.position, out.fused_measurement)
    parents, children = BONES.T
    lengths = np.linalg.norm(out.position[:, children] - out.position[:, parents], axis=-1)
    fused = (state[:, children] == 2) & (state[:, parents] == 2)
    median = np.array([np.median(lengths[fused[:, b], b]) for b in range(len(BONES))])
    predicted = state[:, children] == 1
    assert predicted[400:430][:, np.isin(children, BLANKED)].sum() >= 4 * 8
    ratio = lengths[predicted] / np.broadcast_to(median, lengths.shape)[predicted]
    assert ratio.max() < 1.5
    assert (state[415:430, BLANKED] == 0).all()  # past the 0.3 s horizon
    assert (state[432:, BLANKED] == 2).mean() > 0.9  # seen again
