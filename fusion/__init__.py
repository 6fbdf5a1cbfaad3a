"""Multi-sensor skeleton fusion: numpy arrays in, numpy arrays out (DESIGN.md, ``fusion/``).

The proposed method (`FusionStep`), its baselines, RTS smoothing of a finished session, and
`make_method` to build any of them by its name (docs/method.md). Every method is one
numba-compiled kernel (`fusion.kernel`) with two entry points: ``step(FrameGroup)`` per frame,
and ``run_block(FrameBlock) -> BlockResult`` a block of frames at a time. Nothing compiles at
import: each kernel compiles on its first call, once per machine (numba's on-disk cache). The
filterpy oracle lives in `fusion.reference`, imported on its own.
"""

from fusion.baselines import Average, Centre, CentreKF, ConfidenceAverage, Gated
from fusion.block import BlockResult, FilterState, FrameBlock
from fusion.config import PRESET_SWITCHES, PRESETS, FusionConfig, MotionModel
from fusion.engine import FusionStep
from fusion.errors import FusionError
from fusion.frames import FrameGroup, TrackingState
from fusion.geometry import SensorGeometry
from fusion.methods import METHOD_NAMES, FusionMethod, SmoothingMethod, make_method
from fusion.result import StepResult
from fusion.runner import KernelMethod
from fusion.smoother import ForwardHistory, SmoothedFusion, SmoothedTrack

__all__ = [
    "METHOD_NAMES",
    "PRESETS",
    "PRESET_SWITCHES",
    "Average",
    "BlockResult",
    "Centre",
    "CentreKF",
    "ConfidenceAverage",
    "FilterState",
    "ForwardHistory",
    "FrameBlock",
    "FrameGroup",
    "FusionConfig",
    "FusionError",
    "FusionMethod",
    "FusionStep",
    "Gated",
    "KernelMethod",
    "MotionModel",
    "SensorGeometry",
    "SmoothedFusion",
    "SmoothedTrack",
    "SmoothingMethod",
    "StepResult",
    "TrackingState",
    "make_method",
]
