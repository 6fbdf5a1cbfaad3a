"""Every fusion method by its METHOD.md name, behind one interface."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from types import MappingProxyType
from typing import Protocol, runtime_checkable

from fusion.baselines import Average, Centre, CentreKF, ConfidenceAverage, Gated
from fusion.block import BlockResult, FrameBlock
from fusion.config import FusionConfig
from fusion.engine import FusionStep
from fusion.errors import FusionError
from fusion.frames import FrameGroup
from fusion.geometry import SensorGeometry
from fusion.result import StepResult
from fusion.smoother import SmoothedFusion, SmoothedTrack


class FusionMethod(Protocol):
    """A streaming method: built for S sensors and J joints, fed one frame group at a time
    (`step`, live use) or a block of frames at a time (`run_block`, a session): both advance
    the same filter state, so a session cut into blocks of any size fuses as one stepped
    frame by frame."""

    def step(self, group: FrameGroup) -> StepResult:
        """Fuse ``group`` and return the estimate with its intermediates."""
        ...

    def run_block(self, block: FrameBlock) -> BlockResult:
        """Fuse the frames of ``block`` in order and return every intermediate of each, by
        name, with a leading frame axis."""
        ...


@runtime_checkable
class SmoothingMethod(FusionMethod, Protocol):
    """A method that is not streaming (``smoothed``): `step` returns each frame's forward
    estimate, and `finish`, after the last frame, the smoothed estimate of every frame, which
    replaces the forward one (`SmoothedTrack.replace_estimate`). Tell it from a streaming method
    with ``isinstance(method, SmoothingMethod)``."""

    def finish(self) -> SmoothedTrack:
        """The smoothed estimate of every frame stepped so far."""
        ...


def _fusion_step(preset: str, *, swaps: bool = True) -> _Builder:
    """A builder of the fusion step with ``preset``'s switches over the config, and without
    swap correction and adaptive theta unless ``swaps``."""

    def build(
        config: FusionConfig, s: int, j: int, _: int, geometry: SensorGeometry | None
    ) -> FusionStep:
        tuned = config.with_preset(preset)
        if not swaps:
            tuned = dataclasses.replace(tuned, swap_correction=False, adaptive_theta=False)
        return FusionStep(tuned, s, j, geometry)

    return build


def _smoothed(
    config: FusionConfig, s: int, j: int, reference: int, geometry: SensorGeometry | None
) -> SmoothedFusion:
    forward = FusionStep(config.with_preset("default"), s, j, geometry)
    return SmoothedFusion(forward, forward.config)


_Builder = Callable[[FusionConfig, int, int, int, SensorGeometry | None], FusionMethod]

_BUILDERS: MappingProxyType[str, _Builder] = MappingProxyType(
    {
        "default": _fusion_step("default"),
        "paper": _fusion_step("paper"),
        "centre": lambda config, s, j, reference, _: Centre(config, s, j, reference),
        "centre_kf": lambda config, s, j, reference, _: CentreKF(config, s, j, reference),
        "average": lambda config, s, j, *_: Average(config, s, j),
        "confidence_average": lambda config, s, j, *_: ConfidenceAverage(config, s, j),
        "default_noswap": _fusion_step("default", swaps=False),
        "gated": lambda config, s, j, *_: Gated(config, s, j),
        "smoothed": _smoothed,
    }
)

METHOD_NAMES: tuple[str, ...] = tuple(_BUILDERS)
"""The method names `make_method` knows, as used by the CLI, JSON and Rerun."""


def make_method(
    name: str,
    config: FusionConfig,
    n_sensors: int,
    n_joints: int,
    reference: int = 0,
    geometry: SensorGeometry | None = None,
) -> FusionMethod:
    """The method ``name`` for ``n_sensors`` sensors and ``n_joints`` joints.

    ``default`` and ``paper`` are the fusion step with that preset's switches (motion model,
    consensus scoring, inferred gain, swap correction, adaptive theta) applied over ``config``,
    which supplies every other constant, so one tuned config serves both; ``default_noswap`` is
    ``default`` without swap correction and adaptive theta, and ``smoothed`` is ``default`` run
    forward and then smoothed: a `SmoothingMethod`, whose ``finish()`` the caller must call
    after the last frame. For any other mix of switches build `FusionStep` from a config
    directly. ``geometry`` is the rig's, which swap correction and adaptive theta need: without
    it they are inactive, and ``default`` fuses as ``default_noswap`` does. The baselines take
    ``config`` as it is (``gated`` with its own ``gated_q_*``); ``centre`` and ``centre_kf``
    follow sensor ``reference``. Raises `FusionError` for an unknown name.
    """
    try:
        builder = _BUILDERS[name]
    except KeyError as err:
        known = ", ".join(METHOD_NAMES)
        raise FusionError(f"unknown fusion method {name!r}; known: {known}") from err
    return builder(config, n_sensors, n_joints, reference, geometry)
