"""Fusion throughput (frames/s): the numba kernel, a block at a time and frame by frame, against
the filterpy reference, for the ``default`` and ``paper`` presets; and the kernel's compile time.

Everything runs in this process on the same generated recording: a 25-joint Kinect v2 body
standing 3 m from the centre of 5 sensors on a half circle (the paper's rig), turning about, its
limbs swinging, so that sensors behind it report mirrored left/right limbs, as a Kinect does.
Every method gets the rig's geometry (with the skeleton's bones and feet), so swap correction,
the adaptive vote threshold, restart facing, adaptive process noise, track recovery,
skeleton-aware coasting with the bone lengths learned from the sensors, and the bone-length
projection all run (with ``default``; ``paper`` has them off). The recording has
what real ones have: joints resting and swinging fast (so consensus scoring runs), noise
growing with depth, outliers, 10 % dropouts (NaN, invalid), inferred joints, and frames skipped
now and then. Every intermediate is
computed (the kernel has no lighter mode).

- ``session_fps``: ``run_block`` over the whole recording in blocks of 1024 frames (how kinlog
  fuses a session), best of 20 fresh runs.
- ``engine_fps``: ``step`` frame by frame (live use), best of 5 fresh runs.
- ``reference_fps``: `fusion.reference.FilterpyReference`, one run.
- ``ratio`` = session_fps / reference_fps, ``stream_ratio`` = engine_fps / reference_fps.
- ``swapped`` and ``raised_theta``: the fractions of sensor-frames the kernel relabelled and of
  votes cast above theta_f, to show the switches were exercised.
- ``compile_cold_s`` / ``compile_cached_s``: a fresh process building and running every method
  once with an empty numba cache directory, then again with the cache it left (``--no-compile``
  skips these).

The flat keys are those of ``--preset`` (``default`` unless told), the other preset's are under
its name. Both the kernel and the reference are timed in this process, so the ratios hold on a
busy machine better than the frames/s do.

    python benchmarks/bench_fusion.py                    # 1500 frames, both presets
    python benchmarks/bench_fusion.py --json --frames 3000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fusion import FrameBlock, FrameGroup, FusionConfig, FusionStep, SensorGeometry
from fusion.reference import FilterpyReference

BLOCK_FRAMES = 1024

FRAME_NS = 33_333_333

BODY = np.array(
    [  # Kinect v2 joints in SDK order, in the body's frame: x left, y up, z forward, m
        [0.0, 0.0, 0.0], [0.0, 0.3, 0.0], [0.0, 0.55, 0.0], [0.0, 0.7, 0.02],  # spine, head
        [0.18, 0.5, 0.0], [0.25, 0.25, 0.0], [0.28, 0.02, 0.05], [0.29, -0.05, 0.06],  # left arm
        [-0.18, 0.5, 0.0], [-0.25, 0.25, 0.0], [-0.28, 0.02, 0.05], [-0.29, -0.05, 0.06],
        [0.1, -0.02, 0.0], [0.11, -0.45, 0.02], [0.11, -0.85, 0.0], [0.11, -0.9, 0.1],  # left leg
        [-0.1, -0.02, 0.0], [-0.11, -0.45, 0.02], [-0.11, -0.85, 0.0], [-0.11, -0.9, 0.1],
        [0.0, 0.5, 0.0],  # spine shoulder
        [0.3, -0.12, 0.07], [0.27, -0.06, 0.1], [-0.3, -0.12, 0.07], [-0.27, -0.06, 0.1],
    ]
)  # fmt: skip
LEFT_RIGHT = np.array([[4, 8], [5, 9], [6, 10], [7, 11], [12, 16], [13, 17], [14, 18], [15, 19],
                       [21, 23], [22, 24]])  # fmt: skip
TORSO = np.array([4, 8, 12, 16])
BONES = np.array([[0, 1], [1, 20], [20, 2], [2, 3], [20, 4], [4, 5], [5, 6], [6, 7], [7, 21],
                  [6, 22], [20, 8], [8, 9], [9, 10], [10, 11], [11, 23], [10, 24], [0, 12],
                  [12, 13], [13, 14], [14, 15], [0, 16], [16, 17], [17, 18], [18, 19]])  # fmt: skip
"""(parent, child) of the Kinect v2 skeleton: what skeleton-aware coasting keeps joints to."""
FEET = np.array([[14, 15], [18, 19]])
"""(ankle, foot): the label-free facing cue at a restart."""
CENTRE = np.array([0.0, 0.0, 3.0])


def rig(n_sensors: int, radius: float = 3.0) -> SensorGeometry:
    """``n_sensors`` sensors on a half circle of ``radius`` around `CENTRE`, all facing it; the
    middle one at the origin looking along +z (the global frame is its frame)."""
    angles = np.linspace(-np.pi / 2, np.pi / 2, n_sensors) if n_sensors > 1 else np.zeros(1)
    outward = np.stack([np.sin(angles), np.zeros_like(angles), -np.cos(angles)], axis=1)
    return SensorGeometry(LEFT_RIGHT, TORSO, CENTRE + radius * outward, -outward, BONES, FEET)


def _mirror() -> np.ndarray:
    """The label each joint gets in a view from behind."""
    mirror = np.arange(len(BODY))
    mirror[LEFT_RIGHT[:, 0]], mirror[LEFT_RIGHT[:, 1]] = LEFT_RIGHT[:, 1], LEFT_RIGHT[:, 0]
    return mirror


MIRROR = _mirror()


def _observe(
    rng: np.random.Generator, truth: np.ndarray, facing: np.ndarray, geometry: SensorGeometry
) -> np.ndarray:
    """(S, J, 3) what each sensor reports of ``truth`` (J, 3): mirrored from behind, with 1 cm
    noise and depth noise 0.01 + 0.001 z^2 m along its axis."""
    behind = (geometry.sensor_positions - truth[0]) @ facing < 0
    seen = np.where(behind[:, None, None], truth[MIRROR], truth)
    axes = geometry.sensor_axes[:, None]
    depth = np.vecdot(seen - geometry.sensor_positions[:, None], axes)
    along = rng.normal(size=depth.shape) * (0.01 + 0.001 * depth**2)
    return seen + rng.normal(scale=0.01, size=seen.shape) + along[..., None] * axes


def recording(n_frames: int, n_sensors: int, seed: int = 0) -> list[FrameGroup]:
    """A reproducible random recording of the rig (see the module docstring)."""
    rng = np.random.default_rng(seed)
    geometry, n_joints = rig(n_sensors), len(BODY)
    phase = rng.uniform(0, 2 * np.pi, size=(n_joints, 1))
    swing = rng.uniform(0.0, 0.15, size=(n_joints, 3)) * (np.arange(n_joints) > 3)[:, None]
    # the body starts facing the centre sensor (yaw pi: forward -z), as a subject walks in
    yaw, turn, shape, t_ns, groups = np.pi, 0.0, (n_sensors, n_joints), 0, []
    for _ in range(n_frames):
        step_ns = FRAME_NS * int(rng.choice([1] * 9 + [2]))
        t_ns += step_ns
        if rng.random() < 0.02:  # now and then a new turning speed, up to 90 deg/s
            turn = rng.uniform(-np.pi / 2, np.pi / 2)
        yaw += turn * step_ns * 1e-9
        left = np.array([np.cos(yaw), 0, -np.sin(yaw)])
        forward = np.array([np.sin(yaw), 0, np.cos(yaw)])
        limbs = BODY + swing * np.sin(2 * np.pi * 1.2 * t_ns * 1e-9 + phase)
        truth = CENTRE + limbs[:, :1] * left + limbs[:, 1:2] * [0, 1, 0] + limbs[:, 2:] * forward
        positions = _observe(rng, truth, forward, geometry)
        positions[rng.random(shape) < 0.02] += 0.4
        valid = rng.random(shape) > 0.1
        positions[~valid] = np.nan
        states = np.where(rng.random(shape) < 0.2, 1, 2).astype(np.uint8)
        groups.append(FrameGroup(t_ns, positions, states, valid))
    return groups


def reference_fps(config: FusionConfig, groups: list[FrameGroup]) -> float:
    """Frames/s of one run of the filterpy reference over ``groups``."""
    n_sensors, n_joints = groups[0].valid.shape
    reference = FilterpyReference(config, n_sensors, n_joints, rig(n_sensors))
    start = time.perf_counter()
    for group in groups:
        reference.step(group)
    return len(groups) / (time.perf_counter() - start)


def engine_fps(config: FusionConfig, groups: list[FrameGroup], repeats: int) -> float:
    """Best frames/s of ``repeats`` fresh kernels stepped frame by frame over ``groups``."""
    n_sensors, n_joints = groups[0].valid.shape
    best = float("inf")
    for _ in range(repeats):
        method = FusionStep(config, n_sensors, n_joints, rig(n_sensors))
        start = time.perf_counter()
        for group in groups:
            method.step(group)
        best = min(best, time.perf_counter() - start)
    return len(groups) / best


def session_fps(config: FusionConfig, block: FrameBlock, repeats: int) -> float:
    """Best frames/s of ``repeats`` fresh kernels fed ``block`` in blocks of `BLOCK_FRAMES`."""
    n_sensors, n_joints = block.valid.shape[1:]
    chunks = [
        FrameBlock(*(field[start : start + BLOCK_FRAMES] for field in block))
        for start in range(0, block.n_frames, BLOCK_FRAMES)
    ]
    best = float("inf")
    for _ in range(repeats):
        method = FusionStep(config, n_sensors, n_joints, rig(n_sensors))
        start = time.perf_counter()
        for chunk in chunks:
            method.run_block(chunk)
        best = min(best, time.perf_counter() - start)
    return block.n_frames / best


def exercised(config: FusionConfig, block: FrameBlock) -> dict[str, float]:
    """Fractions of sensor-frames swapped and of votes cast above theta_f, one kernel run."""
    n_sensors, n_joints = block.valid.shape[1:]
    out = FusionStep(config, n_sensors, n_joints, rig(n_sensors)).run_block(block)
    votes = max(int((out.vote != 0).sum()), 1)
    return {
        "swapped": float(out.swapped.mean()),
        "raised_theta": int((out.theta > config.theta_f).sum()) / votes,
    }


def preset_figures(preset: str, groups: list[FrameGroup], block: FrameBlock) -> dict[str, float]:
    """Every figure of one preset on the recording."""
    config = FusionConfig.preset(preset)
    n_sensors, n_joints = block.valid.shape[1:]
    FusionStep(config, n_sensors, n_joints, rig(n_sensors)).step(groups[0])  # compile or load
    figures = {
        "session_fps": session_fps(config, block, repeats=20),
        "engine_fps": engine_fps(config, groups, repeats=5),
        "reference_fps": reference_fps(config, groups),
    }
    figures["ratio"] = figures["session_fps"] / figures["reference_fps"]
    figures["stream_ratio"] = figures["engine_fps"] / figures["reference_fps"]
    return figures | exercised(config, block)


COMPILE_CHILD = """
import time
start = time.perf_counter()
import numpy as np
from fusion import METHOD_NAMES, FrameBlock, FrameGroup, FusionConfig, SmoothingMethod, make_method
from bench_fusion import rig
group = FrameGroup(0, np.zeros((5, 25, 3)), np.full((5, 25), 2, np.uint8), np.ones((5, 25), bool))
for name in METHOD_NAMES:
    method = make_method(name, FusionConfig(), 5, 25, geometry=rig(5))
    method.step(group)
    method.run_block(FrameBlock.from_groups([group, group]))
    if isinstance(method, SmoothingMethod):
        method.finish()
print(time.perf_counter() - start)
"""


def compile_seconds() -> dict[str, float]:
    """Seconds a fresh process takes to import fusion and run every method once (every entry
    point, ``finish`` included): with an empty numba cache directory (cold: everything compiles),
    then with the cache that left (cached: the start of every later run on the machine)."""
    here = Path(__file__).resolve().parent
    with tempfile.TemporaryDirectory() as cache:
        path = os.pathsep.join([str(here.parent), str(here), os.environ.get("PYTHONPATH", "")])
        env = {**os.environ, "NUMBA_CACHE_DIR": cache, "PYTHONPATH": path}
        times = []
        for _ in range(2):
            done = subprocess.run(
                [sys.executable, "-c", COMPILE_CHILD],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            times.append(float(done.stdout.strip().splitlines()[-1]))
    return {"compile_cold_s": times[0], "compile_cached_s": times[1]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1500, help="frames in the recording")
    parser.add_argument("--sensors", type=int, default=5)
    parser.add_argument(
        "--preset", choices=["default", "paper"], default="default", help="the flat keys' preset"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--no-compile", action="store_true", help="skip the compile timing")
    args = parser.parse_args()

    groups = recording(args.frames, args.sensors)
    block = FrameBlock.from_groups(groups)
    other = "paper" if args.preset == "default" else "default"
    figures: dict[str, object] = dict(preset_figures(args.preset, groups, block))
    figures[other] = preset_figures(other, groups, block)
    if not args.no_compile:
        figures |= compile_seconds()
    if args.json:
        print(json.dumps(figures))
        return
    print(
        f"fusion, {args.sensors} sensors x {len(BODY)} joints, {args.frames} frames, all "
        f"intermediates, blocks of {BLOCK_FRAMES} frames"
    )
    for preset, numbers in ((args.preset, figures), (other, figures[other])):
        assert isinstance(numbers, dict)
        print(
            f"preset {preset}: swapped {numbers['swapped']:.1%} of sensor-frames, "
            f"{numbers['raised_theta']:.1%} of votes above theta_f"
        )
        for name, key in (
            ("session (run_block)", "session_fps"),
            ("engine (step)", "engine_fps"),
            ("reference (filterpy)", "reference_fps"),
        ):
            fps = numbers[key]
            print(f"  {name:22s} {fps:10,.0f} frames/s  {1e6 / fps:9.1f} us/frame")
        print(f"  {'ratio (session)':22s} {numbers['ratio']:10.1f} x")
        print(f"  {'stream ratio (step)':22s} {numbers['stream_ratio']:10.1f} x")
    if "compile_cold_s" in figures:
        print(
            f"compile: cold {figures['compile_cold_s']:.1f} s, "
            f"cached {figures['compile_cached_s']:.1f} s (import and first call of every method)"
        )


if __name__ == "__main__":
    main()
