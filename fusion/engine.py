"""The proposed method of docs/method.md (``default``, ``paper`` and every mix of switches) as a
method object: `fusion.kernel.fusion_block` with its constants, rig and state."""

from __future__ import annotations

from fusion.block import Rig, kernel_params
from fusion.config import FusionConfig
from fusion.geometry import SensorGeometry
from fusion.runner import KernelMethod


class FusionStep(KernelMethod):
    """Multi-sensor Kalman fusion of one body with likelihood and motion-continuity noise.

    Per frame (`fusion.kernel.fusion_frame`, docs/method.md): predict over the measured dt;
    with ``swap_correction``, relabel the left/right joints of the sensors that see the body's
    back; likelihood noise r = r0 / max(exp(-d2 / 2), l_min) under the prediction; the motion
    vote against the previous posterior with threshold theta_f (or, with ``adaptive_theta``,
    max(theta_f, k sigma(z))); a joint is fast when its moved votes outnumber its still ones;
    discontinuous observations take the joint's largest noise times ``discontinuity_gain``; with
    ``consensus_scoring`` a fast joint's agreeing observations are re-scored around their mean;
    inferred ones are multiplied by ``inferred_gain``; then one inverse-variance fusion and one
    Kalman update per joint. A joint first seen, or unseen longer than ``reinit_after_s``,
    restarts at its fused observations (noise r0, times the inferred gain; no vote).

    Swap correction and adaptive theta need to know where the sensors stand: without a
    ``geometry`` they are inactive whatever the config says.
    """

    def __init__(
        self,
        config: FusionConfig,
        n_sensors: int,
        n_joints: int,
        geometry: SensorGeometry | None = None,
    ) -> None:
        rig = Rig.of(geometry, n_sensors, n_joints)
        params = kernel_params(config, geometry=geometry is not None, fusion_rules=True)
        super().__init__(config, n_sensors, n_joints, "run_fusion", params, rig)
