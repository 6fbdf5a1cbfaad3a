"""The fusion method re-implemented the obvious way on filterpy: the engine's test oracle and
benchmark baseline, never the production path.

One `filterpy.kalman.KalmanFilter` per joint with the full per-joint state (6 for constant
velocity, ordered [x, vx, y, vy, z, vz] to match ``Q_continuous_white_noise``'s
``order_by_dim=True`` blocks; 3 for the position model), and the noise rules, swap correction and
the adaptive vote threshold written out again joint by joint and sensor by sensor in plain
Python. It shares no code with the engine: only the config, the geometry, the frame group and
the result containers.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from fusion.config import FusionConfig
from fusion.frames import FrameGroup
from fusion.geometry import SensorGeometry
from fusion.result import StepResult


@dataclass
class _Observation:
    """One sensor's view of one joint and how the rules scored it."""

    sensor: int
    z: np.ndarray
    inferred: bool
    d2: float = math.nan
    likelihood: float = math.nan
    likelihood_noise: float = math.nan
    theta: float = math.nan
    vote: int = 0
    noise: float = math.nan


class FilterpyReference:
    """Same constructor and ``step`` as `fusion.FusionStep`, one filterpy filter per joint."""

    def __init__(
        self,
        config: FusionConfig,
        n_sensors: int,
        n_joints: int,
        geometry: SensorGeometry | None = None,
    ) -> None:
        self.config = config
        self.n_sensors = n_sensors
        self.n_joints = n_joints
        self.geometry = geometry
        self._constant_velocity = config.motion_model == "constant_velocity"
        self.filters = [self._new_filter() for _ in range(n_joints)]
        self._last_seen_ns: list[int | None] = [None] * n_joints
        self._last_t_ns: int | None = None
        self._swaps = geometry is not None and config.swap_correction
        self._adaptive = geometry is not None and config.adaptive_theta
        self._adaptive_q = config.adaptive_process_noise and self._constant_velocity
        self._q = [config.adaptive_q_start] * n_joints
        """Each joint's own q_accel (adaptive process noise)."""
        self._nis = [1.0] * n_joints
        self._disagreed = [0] * n_joints
        self._mirrored = 0
        """Frames in a row the feet showed a facing against the predicted torso's."""
        self._bone: list[float | None] = [None] * n_joints
        self._bone_samples = [0] * n_joints
        """Frames each bone's lengths were folded into its running mean."""
        self._bone_moments = [(math.nan, 0.0)] * n_joints
        """Each bone's running mean of its lengths and of their squared deviations."""
        self._parent: dict[int, int] = {}
        if geometry is not None:
            self._parent = {int(child): int(parent) for parent, child in geometry.bones}
        self._partner: dict[int, int] = {}
        """Each paired joint's left/right counterpart."""
        for left, right in [] if geometry is None else geometry.left_right.tolist():
            self._partner[left], self._partner[right] = right, left

    def _new_filter(self) -> KalmanFilter:
        dim_x = 6 if self._constant_velocity else 3
        kf = KalmanFilter(dim_x=dim_x, dim_z=3)
        kf.H = np.zeros((3, dim_x))
        for axis in range(3):
            kf.H[axis, axis * dim_x // 3] = 1.0
        return kf

    def _transition(self, dt: float, joint: int) -> tuple[np.ndarray, np.ndarray]:
        if self._constant_velocity:
            F = np.kron(np.eye(3), np.array([[1.0, dt], [0.0, 1.0]]))
            q = self._q[joint] if self._adaptive_q else self.config.q_accel
            Q = Q_continuous_white_noise(dim=2, dt=dt, spectral_density=q, block_size=3)
            return F, Q
        return np.eye(3), np.eye(3) * self.config.q_position * dt

    def _interval(self, t_ns: int) -> float:
        last, self._last_t_ns = self._last_t_ns, t_ns
        if last is None or t_ns - last <= 0:
            return self.config.nominal_dt_s
        return (t_ns - last) / 1e9

    def step(self, group: FrameGroup) -> StepResult:
        """Fuse one frame group joint by joint."""
        dt = self._interval(group.t_ns)
        result = _empty_result(group.t_ns, dt, self.n_sensors, self.n_joints)
        previous = [(kf.H @ kf.x).ravel() for kf in self.filters]
        for joint, kf in enumerate(self.filters):
            F, Q = self._transition(dt, joint)
            kf.predict(F=F, Q=Q)
        if self._swaps and self.config.restart_facing:
            fresh = [self._fresh(joint, group.t_ns) for joint in range(self.n_joints)]
            if self._mirror_recovery(group, fresh):
                result.mirror_recovered[list(self._partner)] = True
        if self._swaps:
            fresh = [self._fresh(joint, group.t_ns) for joint in range(self.n_joints)]
            for sensor in range(self.n_sensors):
                result.swapped[sensor] = self._swap(group, sensor, fresh)
            group = self._relabelled(group, result.swapped)
        for joint in range(self.n_joints):
            self._step_joint(joint, group, previous[joint], result)
        if self.config.skeleton_coasting:
            for joint in sorted(range(self.n_joints), key=self._depth):
                self._coast(joint, group, dt, result)
            if self.config.bone_projection:
                self._project(result)
        return result

    def _project(self, result: StepResult) -> None:
        """Bone-length projection of the joints with an estimate (`project_estimates`): into
        the filters with feedback, else into copies published as the estimate."""
        stride = 2 if self._constant_velocity else 1
        active = [bool(np.isfinite(result.position[j]).all()) for j in range(self.n_joints)]
        feedback = self.config.bone_projection_feedback
        states = [kf.x if feedback else kf.x.copy() for kf in self.filters]
        order = sorted(sorted(self._parent), key=self._depth)  # by depth, then index
        lengths = {j: bone for j, bone in enumerate(self._bone) if bone is not None}
        project_estimates(
            states, [kf.P for kf in self.filters], [(j, self._parent[j]) for j in order],
            lengths, active, self.config.bone_projection_sweeps, stride,
        )  # fmt: skip
        for joint in range(self.n_joints):
            if active[joint]:
                x = states[joint].ravel()
                result.position[joint] = x[0::stride]
                if self._constant_velocity:
                    result.velocity[joint] = x[1::2]

    def _depth(self, joint: int) -> int:
        """How many bones lie between ``joint`` and its root."""
        parent = self._parent.get(joint)
        return 0 if parent is None else 1 + self._depth(parent)

    def _coast(self, joint: int, group: FrameGroup, dt: float, result: StepResult) -> None:
        """Skeleton-aware coasting of one joint: learn its bone's length (``sensors``: the
        sensors' own lengths in ``group``, relabelled; else the fused measurements'); an
        unobserved one decays its velocity, D = diag(1, f) per axis on x and P, is put at the
        bone length from its parent, and is dropped past the horizon."""
        t_ns = group.t_ns
        parent = self._parent.get(joint)
        source = self.config.bone_length_source
        lengths: list[float] = []
        if parent is not None and source == "sensors":
            lengths = self._sensors_lengths(joint, parent, group)
        elif parent is not None:
            z, zp = result.fused_measurement[joint], result.fused_measurement[parent]
            if np.isfinite(z).all() and np.isfinite(zp).all():
                lengths = [float(np.linalg.norm(z - zp))]
        if lengths and source == "fused_median":
            bone = self._bone[joint]
            step = self.config.bone_median_step_m
            if bone is None:
                self._bone[joint] = lengths[0]
            else:
                self._bone[joint] = bone + step * float(np.sign(lengths[0] - bone))
        elif lengths:
            self._average_bone(joint, lengths)
        bone = self._bone[joint]
        result.bone_length[joint] = math.nan if bone is None else bone
        kf = self.filters[joint]
        if not result.predicted[joint]:
            constrain = self.config.bone_constraint and self._last_seen_ns[joint] is not None
            if (
                constrain
                and parent is not None
                and self._last_seen_ns[parent] is not None
                and bone is not None
            ):
                self._place(joint, parent, bone, self.config.bone_constraint_weight)
                self._record_state(kf, joint, result)
            return
        if self._constant_velocity:
            f = math.exp(-dt / self.config.coast_velocity_time_s)
            D = np.kron(np.eye(3), np.diag([1.0, f]))
            kf.x = D @ kf.x
            kf.P = D @ kf.P @ D.T
        if parent is not None and bone is not None and self._last_seen_ns[parent] is not None:
            self._place(joint, parent, bone, 1.0)
        self._record_state(kf, joint, result)
        last = self._last_seen_ns[joint]
        if last is not None and (t_ns - last) / 1e9 > self.config.coast_horizon_s:
            result.predicted[joint] = False
            for name in (
                "position", "velocity", "position_variance", "velocity_variance",
                "position_velocity_covariance",
            ):  # fmt: skip
                getattr(result, name)[joint] = math.nan

    def _sensors_lengths(self, joint: int, parent: int, group: FrameGroup) -> list[float]:
        """The distance of the two joints in every sensor that tracks both (state 2)."""
        lengths = []
        for sensor in range(self.n_sensors):
            zj = self._observed_z(group, sensor, joint)
            zp = self._observed_z(group, sensor, parent)
            states = group.tracking_state[sensor, [joint, parent]]
            if zj is not None and zp is not None and int(states.min()) >= 2:
                lengths.append(float(np.linalg.norm(zj - zp)))
        return lengths

    def _average_bone(self, joint: int, lengths: list[float]) -> None:
        """The bone's running mean m and spread v of this frame's ``lengths``, and its
        noise-corrected length: at the first frame m = mean(l), v = 0; then with the
        deviations e = l - m (clipped to the clip radius past the warm-up)
        m += max(1 / n, 1 / memory) mean(e) and v += max(1 / (n - 1), 1 / memory)
        (mean(e^2) - v); L^2 = m^2 - 2 v, at least (m / 2)^2."""
        config = self.config
        samples = self._bone_samples[joint]
        self._bone_samples[joint] = n = samples + 1
        memory = config.bone_length_memory_frames
        if samples == 0:
            mean, spread = float(np.mean(lengths)), 0.0
        else:
            mean, spread = self._bone_moments[joint]
            deviations = np.array(lengths) - mean
            if samples >= config.bone_length_warmup_frames:
                clip = config.bone_length_clip_m
                deviations = np.clip(deviations, -clip, clip)
            mean += max(1 / n, 1 / memory) * float(np.mean(deviations))
            spread += max(1 / (n - 1), 1 / memory) * (float(np.mean(deviations**2)) - spread)
        self._bone_moments[joint] = (mean, spread)
        self._bone[joint] = math.sqrt(max(mean**2 - 2 * spread, mean**2 / 4))

    def _fresh(self, joint: int, t_ns: int) -> bool:
        """The joint was observed within reinit_after_s: its prediction can be scored against."""
        last = self._last_seen_ns[joint]
        return last is not None and (t_ns - last) / 1e9 <= self.config.reinit_after_s

    def _predicted(self, joint: int) -> np.ndarray:
        kf = self.filters[joint]
        return np.asarray(kf.H @ kf.x).ravel()

    @property
    def _rig(self) -> SensorGeometry:
        """The geometry, which swap correction and adaptive theta are only on with."""
        if self.geometry is None:
            raise AssertionError("swap correction and adaptive theta need a geometry")
        return self.geometry

    def _log_likelihood(self, joint: int, z: np.ndarray) -> float:
        """log max(l, l_min) of ``z`` under the prediction of ``joint``."""
        kf = self.filters[joint]
        likelihood = self._likelihood(kf, z, self._predicted(joint))[1]
        return math.log(max(likelihood, self.config.l_min))

    def _swap(self, group: FrameGroup, sensor: int, fresh: list[bool]) -> bool:
        """Relabel ``sensor``: its paired observations are likelier exchanged than as reported
        (each pair scored only if both its joints are fresh), or, equally likely, the predicted
        torso faces away from it."""
        as_reported = exchanged = 0.0
        for joint, partner in self._partner.items():
            z = self._observed_z(group, sensor, joint)
            if z is not None and fresh[joint] and fresh[partner]:
                as_reported += self._log_likelihood(joint, z)
                exchanged += self._log_likelihood(partner, z)
        if exchanged != as_reported:
            return exchanged > as_reported
        if all(fresh[j] for j in self._rig.torso):
            return self._faces_away(sensor)
        return self.config.restart_facing and self._behind_observed_facing(group, sensor)

    def _mirror_recovery(self, group: FrameGroup, fresh: list[bool]) -> bool:
        """Facing recovery: when the feet decide the observed facing and it points against
        the predicted torso's normal (its four joints fresh) for facing_recovery_frames frames
        in a row, exchange the filters' x and P of every left/right pair."""
        observed = self._observed_facing(group)
        if observed is None or not observed[0]:
            return False
        if not all(fresh[int(j)] for j in self._rig.torso):
            self._mirrored = 0
            return False
        ls, rs, lh, rh = (self._predicted(int(j)) for j in self._rig.torso)
        normal = np.cross(ls - rs + lh - rh, ls + rs - lh - rh)
        self._mirrored = self._mirrored + 1 if float(np.dot(normal, observed[1])) < 0 else 0
        if self._mirrored < self.config.facing_recovery_frames:
            return False
        self._mirrored = 0
        for joint, partner in self._partner.items():
            if joint < partner:
                a, b = self.filters[joint], self.filters[partner]
                a.x, b.x = b.x.copy(), a.x.copy()
                a.P, b.P = b.P.copy(), a.P.copy()
        return True

    def _behind_observed_facing(self, group: FrameGroup, sensor: int) -> bool:
        """At a restart: the sensor is behind the facing this frame's observations show."""
        observed = self._observed_facing(group)
        if observed is None:
            return False
        to_sensor = self._rig.sensor_positions[sensor] - observed[2]
        return float(np.dot(to_sensor, observed[1])) < 0

    def _observed_facing(self, group: FrameGroup) -> tuple[bool, np.ndarray, np.ndarray] | None:
        """The facing this frame's observations show, by label-free cues, as (decided by the
        feet, forward, torso centre), or None without a sensor that sees the whole torso: up
        from the sum of shoulders minus hips over those sensors, forward from the feet
        (foot - ankle summed, across up) or, if they are too short, from the sum of those
        sensors' unit torso normals."""
        torso = [int(j) for j in self._rig.torso]
        views = [
            s
            for s in range(self.n_sensors)
            if all(self._observed_z(group, s, j) is not None for j in torso)
        ]
        if not views:
            return None
        up, centre, normals = np.zeros(3), np.zeros(3), np.zeros(3)
        for s in views:
            ls, rs, lh, rh = (np.asarray(group.positions[s, j], dtype=float) for j in torso)
            here = ls + rs - lh - rh
            up += here
            centre += (ls + rs + lh + rh) / 4
            normal = np.cross(ls - rs + lh - rh, here)
            if np.linalg.norm(normal) > 0:
                normals += normal / np.linalg.norm(normal)
        if np.linalg.norm(up) == 0:
            return None
        up /= np.linalg.norm(up)
        feet = np.zeros(3)
        for s in range(self.n_sensors):
            for ankle, foot in self._rig.feet.tolist():
                za, zf = self._observed_z(group, s, ankle), self._observed_z(group, s, foot)
                if za is not None and zf is not None:
                    feet += zf - za
        feet -= np.dot(feet, up) * up
        by_feet = bool(np.linalg.norm(feet) >= self.config.facing_feet_min_m)
        return by_feet, (feet if by_feet else normals), centre / len(views)

    def _faces_away(self, sensor: int) -> bool:
        """The predicted torso's normal (left x up, right-handed) points away from ``sensor``."""
        ls, rs, lh, rh = (self._predicted(int(j)) for j in self._rig.torso)
        left = (ls - rs + lh - rh) / 2
        up = (ls + rs) / 2 - (lh + rh) / 2
        centre = (ls + rs + lh + rh) / 4
        to_sensor = self._rig.sensor_positions[sensor] - centre
        return float(np.dot(np.cross(left, up), to_sensor)) < 0

    def _relabelled(self, group: FrameGroup, swapped: np.ndarray) -> FrameGroup:
        """``group`` with the left/right columns of the ``swapped`` sensors exchanged."""
        positions = group.positions.copy()
        states = group.tracking_state.copy()
        valid = group.valid.copy()
        for sensor in np.flatnonzero(swapped):
            for joint, partner in self._partner.items():
                positions[sensor, joint] = group.positions[sensor, partner]
                states[sensor, joint] = group.tracking_state[sensor, partner]
                valid[sensor, joint] = group.valid[sensor, partner]
        return FrameGroup(group.t_ns, positions, states, valid)

    def _theta(self, o: _Observation) -> float:
        """The vote threshold of ``o``: theta_f, or max(theta_f, k (a + b z^2)) at its depth."""
        config = self.config
        if not self._adaptive:
            return config.theta_f
        origin = self._rig.sensor_positions[o.sensor]
        depth = float(np.dot(o.z - origin, self._rig.sensor_axes[o.sensor]))
        sigma = config.depth_noise_a + config.depth_noise_b * depth**2
        return max(config.theta_f, config.adaptive_theta_k * sigma)

    @staticmethod
    def _observed_z(group: FrameGroup, sensor: int, joint: int) -> np.ndarray | None:
        """The position ``sensor`` reports for ``joint``, if it is an observation."""
        z = np.asarray(group.positions[sensor, joint], dtype=float)
        state = int(group.tracking_state[sensor, joint])
        if group.valid[sensor, joint] and state != 0 and all(math.isfinite(c) for c in z):
            return z.copy()
        return None

    def _observations(self, group: FrameGroup, joint: int) -> list[_Observation]:
        found = []
        for sensor in range(self.n_sensors):
            z = self._observed_z(group, sensor, joint)
            if z is not None:
                inferred = int(group.tracking_state[sensor, joint]) == 1
                found.append(_Observation(sensor, z, inferred=inferred))
        return found

    def _step_joint(
        self, joint: int, group: FrameGroup, previous: np.ndarray, result: StepResult
    ) -> None:
        kf = self.filters[joint]
        observations = self._observations(group, joint)
        if observations:
            last = self._last_seen_ns[joint]
            due = last is None or (group.t_ns - last) / 1e9 > self.config.reinit_after_s
            self._last_seen_ns[joint] = group.t_ns
            if due:
                self._unscored(observations)
            else:
                result.fast[joint] = self._score(kf, observations, previous)
            z, R = self._fuse(observations)
            result.fused_measurement[joint], result.fused_noise[joint] = z, R
            recovering = (
                not due and self.config.track_recovery and self._recovering(joint, observations)
            )
            if due or recovering:
                self._disagreed[joint] = 0
            result.reinitialised[joint] = due or recovering
            result.recovered[joint] = recovering
            if due or recovering:
                self._restart(kf, z)
            else:
                prior = kf.P.copy()
                kf.update(z, R=R * np.eye(3))
                result.innovation[joint] = kf.y.ravel()
                if self._adaptive_q:
                    self._adapt(joint, kf.y.ravel(), prior, observations)
        result.process_noise[joint] = (
            self._q[joint]
            if self._adaptive_q
            else (self.config.q_accel if self._constant_velocity else self.config.q_position)
        )
        result.predicted[joint] = self._last_seen_ns[joint] is not None and not observations
        for o in observations:
            for name in ("d2", "likelihood", "likelihood_noise", "theta", "vote", "noise"):
                getattr(result, name)[o.sensor, joint] = getattr(o, name)
        if self._last_seen_ns[joint] is not None:
            self._record_state(kf, joint, result)

    def _place(self, joint: int, parent: int, bone: float, weight: float) -> None:
        """Move ``joint``'s position the fraction ``weight`` of the way to distance ``bone``
        from its parent's, on the line through both."""
        origin = self._predicted(parent)
        offset = self._predicted(joint) - origin
        distance = float(np.linalg.norm(offset))
        if distance > 0:
            target = origin + offset * (bone / distance)
            here = self._predicted(joint)
            stride = 2 if self._constant_velocity else 1
            self.filters[joint].x[0::stride, 0] = here + weight * (target - here)

    def _recovering(self, joint: int, observations: list[_Observation]) -> bool:
        """Track recovery: count the frames in a row in which at least two observations lie
        within recovery_agreement_m of their mean and all beyond recovery_d2 of the
        prediction; True when the count reaches recovery_frames."""
        config = self.config
        mean = np.mean([o.z for o in observations], axis=0)
        agree = len(observations) >= 2 and all(
            float(np.linalg.norm(o.z - mean)) <= config.recovery_agreement_m for o in observations
        )
        if agree and all(o.d2 > config.recovery_d2 for o in observations):
            self._disagreed[joint] += 1
        else:
            self._disagreed[joint] = 0
        return self._disagreed[joint] >= config.recovery_frames

    def _adapt(
        self, joint: int, y: np.ndarray, prior: np.ndarray, observations: list[_Observation]
    ) -> None:
        """Adaptive process noise: NIS of the innovation under H P- H^T + R0 I (R0 the fused
        noise of fully likely observations), smoothed, then q times it, bounded."""
        config = self.config
        kf = self.filters[joint]
        r_nominal = 1.0 / sum(
            1.0 / (config.r0 * (config.inferred_gain if o.inferred else 1.0)) for o in observations
        )
        S = kf.H @ prior @ kf.H.T + r_nominal * np.eye(3)
        nis = float(y @ np.linalg.solve(S, y)) / 3
        a = config.adaptive_q_smoothing
        self._nis[joint] = (1 - a) * self._nis[joint] + a * nis
        step = config.adaptive_q_max_step
        factor = float(np.clip(self._nis[joint] / config.adaptive_q_target_nis, 1 / step, step))
        q = float(np.clip(self._q[joint] * factor, config.adaptive_q_min, config.adaptive_q_max))
        self._q[joint] = q

    def _unscored(self, observations: list[_Observation]) -> None:
        """A (re)initialised joint has no prediction to score against: noise r0 (times the
        inferred gain), no vote."""
        for o in observations:
            o.likelihood_noise = self.config.r0
            o.noise = self.config.r0 * (self.config.inferred_gain if o.inferred else 1.0)

    def _restart(self, kf: KalmanFilter, z: np.ndarray) -> None:
        """Restart at ``z``, at rest, with the initial variances."""
        position_variance = self.config.initial_position_variance
        if self._constant_velocity:
            kf.x = np.array([[z[0]], [0.0], [z[1]], [0.0], [z[2]], [0.0]])
            kf.P = np.diag([position_variance, self.config.initial_velocity_variance] * 3)
        else:
            kf.x = z.reshape(3, 1).copy()
            kf.P = np.eye(3) * position_variance

    def _likelihood(self, kf: KalmanFilter, z: np.ndarray, centre: np.ndarray) -> tuple[float, ...]:
        """d2 of ``z`` from ``centre`` under S = H P- H^T + r0 I, its likelihood and noise."""
        S = kf.H @ kf.P @ kf.H.T + self.config.r0 * np.eye(3)
        y = z - centre
        d2 = float(y @ np.linalg.inv(S) @ y)
        likelihood = math.exp(-d2 / 2)
        return d2, likelihood, self.config.r0 / max(likelihood, self.config.l_min)

    def _score(
        self, kf: KalmanFilter, observations: list[_Observation], previous: np.ndarray
    ) -> bool:
        """Score every observation, apply Algorithm I, and return whether the joint is fast."""
        predicted = (kf.H @ kf.x).ravel()
        positives = 0
        for o in observations:
            o.d2, o.likelihood, o.likelihood_noise = self._likelihood(kf, o.z, predicted)
            o.theta = self._theta(o)
            moved = float(np.linalg.norm(o.z - previous)) > o.theta
            o.vote = 1 if moved else -1
            positives += moved
        fast = positives > len(observations) / 2
        worst = max(o.likelihood_noise for o in observations)
        agreeing = [o for o in observations if fast and o.vote == 1]
        # (only read for a fast joint, which has an agreeing observation)
        consensus = (
            np.asarray(sum(o.z for o in agreeing) / len(agreeing)) if agreeing else predicted
        )
        for o in observations:
            if (o.vote == 1) != fast:
                o.noise = worst * self.config.discontinuity_gain
            elif fast and self.config.consensus_scoring:
                o.noise = self._likelihood(kf, o.z, consensus)[2]
            else:
                o.noise = o.likelihood_noise
            if o.inferred:
                o.noise *= self.config.inferred_gain
        return fast

    @staticmethod
    def _fuse(observations: list[_Observation]) -> tuple[np.ndarray, float]:
        """Inverse-variance fusion: R = 1 / sum(1 / r_i), z = R sum(z_i / r_i)."""
        R = 1.0 / sum(1.0 / o.noise for o in observations)
        return np.asarray(R * sum(o.z / o.noise for o in observations)), R

    def _record_state(self, kf: KalmanFilter, joint: int, result: StepResult) -> None:
        x = kf.x.ravel()
        if self._constant_velocity:
            result.position[joint] = x[0::2]
            result.velocity[joint] = x[1::2]
            result.position_variance[joint] = kf.P[0, 0]
            result.velocity_variance[joint] = kf.P[1, 1]
            result.position_velocity_covariance[joint] = kf.P[0, 1]
        else:
            result.position[joint] = x
            result.position_variance[joint] = kf.P[0, 0]


def project_estimates(
    states: list[np.ndarray],
    covariances: list[np.ndarray],
    bones: list[tuple[int, int]],
    lengths: dict[int, float],
    active: list[bool],
    sweeps: int,
    stride: int,
) -> None:
    """Simon & Chia's estimate projection onto the bone lengths, in place: per joint its state
    ``states[j]`` (filterpy's column x, positions every ``stride``-th entry) and covariance P;
    ``bones`` the (child, parent) pairs root to leaves; a bone acts when both its joints are
    ``active`` and its child has a length in ``lengths``. For each bone in turn the constraint
    g(x) = 0 linearised at the estimate, D its 1 x 2n Jacobian on the stacked state
    [x_parent; x_child] and P the two joints' block-diagonal covariance:
    x -= P D^T (D P D^T)^-1 g(x). ``sweeps`` sweeps with g = |x_c - x_p|^2 - L^2, then one
    with g = |x_c - x_p| - L and the parent's block zeroed (held), which puts the child at
    L exactly."""
    dim = states[0].shape[0]
    for sweep in range(sweeps + 1):
        held = sweep == sweeps
        for child, parent in bones:
            if child not in lengths or not (active[child] and active[parent]):
                continue
            bone = lengths[child]
            offset = states[child][0::stride, 0] - states[parent][0::stride, 0]
            distance = float(np.linalg.norm(offset))
            if distance == 0:
                continue
            direction = offset / distance if held else 2 * offset  # dg/dx_c
            D = np.zeros((1, 2 * dim))
            D[0, 0:dim:stride] = -direction
            D[0, dim::stride] = direction
            P = np.zeros((2 * dim, 2 * dim))
            if not held:
                P[:dim, :dim] = covariances[parent]
            P[dim:, dim:] = covariances[child]
            gain = P @ D.T / (D @ P @ D.T).item()
            residual = bone - distance if held else bone**2 - distance**2
            step = gain[:, 0] * residual
            states[parent][:, 0] += step[:dim]
            states[child][:, 0] += step[dim:]


def _empty_result(t_ns: int, dt: float, n_sensors: int, n_joints: int) -> StepResult:
    def nan(*shape: int) -> np.ndarray:
        return np.full(shape, np.nan)

    return StepResult(
        t_ns=t_ns,
        dt_s=dt,
        d2=nan(n_sensors, n_joints),
        likelihood=nan(n_sensors, n_joints),
        vote=np.zeros((n_sensors, n_joints), dtype=np.int8),
        likelihood_noise=nan(n_sensors, n_joints),
        noise=nan(n_sensors, n_joints),
        fast=np.zeros(n_joints, dtype=bool),
        theta=nan(n_sensors, n_joints),
        swapped=np.zeros(n_sensors, dtype=bool),
        fused_measurement=nan(n_joints, 3),
        fused_noise=nan(n_joints),
        innovation=nan(n_joints, 3),
        position=nan(n_joints, 3),
        velocity=nan(n_joints, 3),
        position_variance=nan(n_joints),
        velocity_variance=nan(n_joints),
        position_velocity_covariance=nan(n_joints),
        reinitialised=np.zeros(n_joints, dtype=bool),
        process_noise=nan(n_joints),
        recovered=np.zeros(n_joints, dtype=bool),
        predicted=np.zeros(n_joints, dtype=bool),
        bone_length=nan(n_joints),
        mirror_recovered=np.zeros(n_joints, dtype=bool),
    )
