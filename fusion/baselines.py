"""The baselines of docs/method.md with the fusion step's interface (``step`` and
``run_block``, same constructor shape), each a kernel of `fusion.kernel`. Their results carry
NaN for the intermediates they do not compute (no vote: 0; not fast, not swapped: False), as
read-only constants (`RAW_ABSENT`, `CENTRE_KF_ABSENT`, `GATED_ABSENT`)."""

from __future__ import annotations

import dataclasses
import math
from types import MappingProxyType

import numpy as np

from fusion.block import BlockResult, Rig, kernel_params
from fusion.chisquare import chi_square_3_quantile
from fusion.config import FusionConfig
from fusion.errors import FusionError
from fusion.runner import KernelMethod

_CENTRE, _AVERAGE, _CONFIDENCE = 0, 1, 2
"""``raw_weighting`` of `fusion.kernel.raw_block`: which raw combination."""


def _absent_value(array: np.ndarray) -> object:
    """What a field holds where nothing computes it: NaN, 0 (votes) or False (flags)."""
    kind = array.dtype.kind
    return math.nan if kind == "f" else False if kind == "b" else 0


_FIELDS = BlockResult.empty(0, 1, 1)._asdict()


def _absent(names: tuple[str, ...]) -> MappingProxyType[str, object]:
    """The fields ``names`` with their `_absent_value`: what a baseline's results hold as
    read-only constants (`BlockResult.empty`), which cost a recording's blocks no memory and
    the kernel no time."""
    return MappingProxyType({name: _absent_value(_FIELDS[name]) for name in names})


SCORES = ("likelihood", "likelihood_noise", "theta", "vote", "swapped", "mirror_recovered",
          "fast", "recovered", "bone_length")  # fmt: skip
"""The proposed method's scores and rules that no baseline computes."""

RAW_COMPUTED = ("t_ns", "dt_s", "position", "fused_measurement")
"""The result fields a raw baseline computes (`fusion.kernel.raw_block`)."""

RAW_ABSENT = _absent(tuple(name for name in _FIELDS if name not in RAW_COMPUTED))
"""A raw baseline's every other field."""

CENTRE_KF_ABSENT = _absent(("d2", *SCORES))
"""What ``centre_kf`` does not compute (`fusion.kernel.centre_kf_block`)."""

GATED_ABSENT = _absent(SCORES)
"""What ``gated`` does not compute: it reports d2 (`fusion.kernel.gated_block`)."""


def _checked_reference(reference: int, n_sensors: int) -> int:
    """``reference`` if it indexes one of the ``n_sensors`` sensors, else raise `FusionError`."""
    if not 0 <= reference < n_sensors:
        raise FusionError(f"reference sensor {reference} is not one of 0..{n_sensors - 1}")
    return reference


class _RawBaseline(KernelMethod):
    """A baseline that combines each frame's observations into the estimate, without a filter
    (`fusion.kernel.raw_block`)."""

    def __init__(
        self, config: FusionConfig, n_sensors: int, n_joints: int, weighting: int, reference: int
    ) -> None:
        params = kernel_params(config, reference=reference, raw_weighting=weighting)
        rig = Rig.of(None, n_sensors, n_joints)
        super().__init__(config, n_sensors, n_joints, "run_raw", params, rig, RAW_ABSENT)


class Centre(_RawBaseline):
    """``centre``: the reference (centre) sensor's observations as they are."""

    def __init__(
        self, config: FusionConfig, n_sensors: int, n_joints: int, reference: int = 0
    ) -> None:
        self.reference = _checked_reference(reference, n_sensors)
        super().__init__(config, n_sensors, n_joints, _CENTRE, reference)


class Average(_RawBaseline):
    """``average``: the simple mean of each joint's observations (the paper's comparison)."""

    def __init__(self, config: FusionConfig, n_sensors: int, n_joints: int) -> None:
        super().__init__(config, n_sensors, n_joints, _AVERAGE, 0)


class ConfidenceAverage(_RawBaseline):
    """``confidence_average``: each joint's observations averaged with weights by tracking
    state, ``confidence_weight_tracked`` and ``confidence_weight_inferred``."""

    def __init__(self, config: FusionConfig, n_sensors: int, n_joints: int) -> None:
        super().__init__(config, n_sensors, n_joints, _CONFIDENCE, 0)


class CentreKF(KernelMethod):
    """``centre_kf``: the reference sensor alone through the same Kalman filter as the fusion
    step (same motion model, q, initialisation), with the fixed noise r0 for every observation:
    no likelihood, no votes, no inferred gain (`fusion.kernel.centre_kf_block`)."""

    def __init__(
        self, config: FusionConfig, n_sensors: int, n_joints: int, reference: int = 0
    ) -> None:
        self.reference = _checked_reference(reference, n_sensors)
        params = kernel_params(config, reference=reference)
        rig = Rig.of(None, n_sensors, n_joints)
        super().__init__(
            config, n_sensors, n_joints, "run_centre_kf", params, rig, CENTRE_KF_ABSENT
        )


class Gated(KernelMethod):
    """``gated`` (Masse et al.): a Kalman filter per joint that accepts an observation when it
    falls inside the chi-square innovation gate and fuses the accepted ones with the fixed noise
    r0: no likelihood noise, no votes (`fusion.kernel.gated_block`).

    The gate: d2 = ||z - x-_pos||^2 / (P-_pos + r0) (the fusion step's d2) within the 3-dof
    chi-square quantile of ``gate_probability``. A joint observed in ``gated_reinit_frames``
    consecutive frames without an accepted observation has lost its track: it restarts from that
    frame's observations, all accepted, as does a joint due for (re)initialisation (first seen,
    or unseen longer than ``reinit_after_s``), which has no prediction to gate against. Frames
    without observations of a joint leave its count as it is. The filter runs with
    ``gated_q_accel`` / ``gated_q_position``, tuned apart from the fusion step's. Reports d2 (NaN
    where there is no prediction) and the noise: r0 where accepted, infinite (weight zero) where
    rejected.
    """

    def __init__(self, config: FusionConfig, n_sensors: int, n_joints: int) -> None:
        self.gate = chi_square_3_quantile(config.gate_probability)
        """The d2 threshold: the 3-dof chi-square quantile of ``gate_probability``."""
        own_q = dataclasses.replace(
            config, q_accel=config.gated_q_accel, q_position=config.gated_q_position
        )
        params = kernel_params(own_q, gate=self.gate)
        rig = Rig.of(None, n_sensors, n_joints)
        super().__init__(config, n_sensors, n_joints, "run_gated", params, rig, GATED_ABSENT)
