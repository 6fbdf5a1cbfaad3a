"""How a recording looks when it opens: colours, series styles and the default blueprint.

One colour per sensor, used for its skeleton, its camera frustum and every series of that
sensor, so a line in a plot and a skeleton in 3D are told apart the same way. The fused
skeleton is white and larger, the ground truth yellow: they stand out from the sensors.

The default blueprint opens on the ``overview`` tab, one screen that answers "which sensor
did the filter trust for this joint, and why": the 3D scene (sensors, fused, truth, a floor
grid under the feet), the mean error of every method over time, and the trust panel of one
focus joint (each sensor's weight in the fused joint and the noise it was fused with). The
other tabs hold the detail: every joint's weight, noise, d2 and vote per sensor, the errors
per joint, and a 3D view with every source (other methods, mocap at its own rate).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from converters.schema import COORDINATES

RGB = tuple[int, int, int]

SENSOR_COLORS: list[RGB] = [
    (60, 140, 255),  # blue
    (255, 127, 14),  # orange
    (50, 200, 80),  # green
    (235, 50, 60),  # red
    (180, 110, 240),  # purple
    (30, 210, 220),  # cyan
    (240, 110, 200),  # pink
    (160, 110, 80),  # brown
    (190, 200, 40),  # olive
    (150, 150, 150),  # grey
]
"""Sensor colours, in manifest order (tab10, brightened for the viewer's dark background;
white and yellow are left to the fused skeleton and the truth)."""

FUSED_COLOR: RGB = (255, 255, 255)
TRUTH_COLOR: RGB = (255, 215, 0)
MOCAP_COLOR: RGB = (200, 170, 40)
METHOD_COLORS: list[RGB] = [(255, 255, 255), (70, 160, 255), (255, 100, 90), (110, 220, 110)]
"""Per recorded method, in order (the primary is white like its skeleton)."""
OTHER_METHOD_COLOR: RGB = (140, 140, 190)

# Point radii, m: the fused skeleton and the truth are drawn bigger than any sensor's.
FUSED_RADIUS = 0.025
TRUTH_RADIUS = 0.018
METHOD_RADIUS = 0.012
MOCAP_RADIUS = 0.010
SENSOR_RADIUS_MIN = 0.004
"""Radius of a sensor's joint that carries no weight (distrusted, or not fused), m."""
SENSOR_RADIUS_FULL = 0.060
"""Radius of a sensor's joint that carries all the weight of its fused joint, m; the radius
grows linearly with the weight in between, so a distrusted sensor visibly shrinks."""


def sensor_color(index: int) -> RGB:
    """The colour of the ``index``-th sensor of the manifest."""
    return SENSOR_COLORS[index % len(SENSOR_COLORS)]


def method_color(index: int) -> RGB:
    """The colour of the ``index``-th recorded method."""
    return METHOD_COLORS[index % len(METHOD_COLORS)]


@dataclass(frozen=True)
class Scene:
    """What the blueprint needs to know about a recording."""

    sensors: Sequence[str]
    methods: Sequence[str]  # the first is the primary
    focus: str  # the focus joint's name
    has_truth: bool
    diagnostics: bool
    floor_up: np.ndarray  # unit vector, global frame
    floor_origin: np.ndarray  # a point on the floor, global frame
    eye: tuple[np.ndarray, np.ndarray] | None = None  # camera position and look target


def floor_grid(up: np.ndarray, origin: np.ndarray) -> rrb.LineGrid3D:
    """The 3D view's grid on the floor plane (Rerun's plane: dot(normal, P) = d)."""
    up = np.asarray(up, dtype=float)
    up = up / np.linalg.norm(up)
    return rrb.LineGrid3D(
        visible=True,
        spacing=0.5,
        plane=rr.components.Plane3D(up, float(up @ np.asarray(origin))),
        stroke_width=1.0,
        color=[120, 120, 120, 160],
    )


def camera_up(convention: str) -> np.ndarray:
    """The up axis of a coordinate convention (the fallback floor normal without a floor
    estimate: the reference camera's own up, through its origin)."""
    view = COORDINATES[convention].view
    axis = np.zeros(3)
    for k, letter in enumerate(view):
        if letter == "U":
            axis[k] = 1.0
        elif letter == "D":
            axis[k] = -1.0
    return axis if axis.any() else np.array([0.0, 1.0, 0.0])


def _series_view(name: str, contents: list[str], **kwargs: object) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(name=name, origin="/", contents=contents, **kwargs)  # type: ignore[arg-type]


def _range(lo: float, hi: float) -> rrb.ScalarAxis:
    return rrb.ScalarAxis(range=(lo, hi), zoom_lock=False)


def trust_views(scene: Scene, noise_cap_cm: float) -> list[rrb.View]:
    """The trust panel of the focus joint: weight per sensor, the noise sd it was fused with,
    d2 (why the noise) and the motion vote."""
    focus = f"focus/{scene.focus}"
    return [
        _series_view(
            f"trust in {scene.focus}: each sensor's weight (share of the fused joint, 0-1)",
            [f"{focus}/weight"],
            axis_y=_range(-0.02, 1.02),
        ),
        _series_view(
            f"{scene.focus}: noise sd it was fused with (cm, capped at {noise_cap_cm:g})",
            [f"{focus}/noise"],
            axis_y=_range(0.0, noise_cap_cm * 1.05),
        ),
        _series_view(
            f"{scene.focus}: d2, squared Mahalanobis distance to the prediction (1)",
            [f"{focus}/d2"],
        ),
        _series_view(
            f"{scene.focus}: motion vote (+1 moved, -1 still, 0 none)",
            [f"{focus}/vote"],
            axis_y=_range(-1.3, 1.3),
        ),
    ]


def spatial_view(scene: Scene, name: str, everything: bool) -> rrb.Spatial3DView:
    """The 3D scene: sensors (radius = weight), fused and truth; ``everything`` adds the
    other methods and the mocap at its own rate."""
    contents = ["/world"]
    for sensor in scene.sensors:
        contents += [f"/world/{sensor}/skeleton", f"/world/{sensor}/camera/**"]
    contents.append("/world/fused/skeleton")
    if scene.has_truth:
        contents.append("/world/truth/skeleton")
    if everything:
        contents = ["/world/**"]
    eye = None
    if scene.eye is not None:
        position, target = scene.eye
        eye = rrb.EyeControls3D(
            kind="Orbital",
            position=position.tolist(),
            look_target=target.tolist(),
            eye_up=(scene.floor_up / np.linalg.norm(scene.floor_up)).tolist(),
        )
    return rrb.Spatial3DView(
        name=name,
        origin="/world",
        contents=contents,
        line_grid=floor_grid(scene.floor_up, scene.floor_origin),
        eye_controls=eye,
    )


def blueprint(scene: Scene, noise_cap_cm: float, active: str = "overview") -> rrb.Blueprint:
    """The default layout (module docstring); ``active`` names the tab it opens on."""
    errors = [f"/error/{m}/mean" for m in scene.methods]
    side: list[rrb.View] = []
    if scene.has_truth:
        side.append(
            _series_view(
                "mean error vs mocap per method (cm, 16 joints)", errors, axis_y=_range(0, 30)
            )
        )
    if scene.diagnostics:
        side += trust_views(scene, noise_cap_cm)[:2]
    overview = rrb.Horizontal(
        spatial_view(scene, "3D (m): sensors sized by trust, fused white, truth yellow", False),
        rrb.Vertical(*side, name="plots") if side else rrb.Vertical(name="plots"),
        column_shares=[3, 2],
        name="overview",
    )
    tabs: list[rrb.Container | rrb.View] = [overview]
    if scene.diagnostics:
        tabs.append(
            rrb.Vertical(*trust_views(scene, noise_cap_cm), row_shares=[3, 2, 2, 1.5], name="trust")
        )
        per_sensor = [
            ("weight", "weight (share of the fused joint, 0-1)"),
            ("noise", f"noise sd (cm, capped at {noise_cap_cm:g})"),
            ("d2", "d2 (1)"),
            ("vote", "vote (+1 moved, -1 still)"),
            ("theta", "vote threshold theta (cm)"),
            ("tracking_state", "tracking state (0 none, 1 inferred, 2 tracked)"),
        ]
        for quantity, label in per_sensor:
            views = [
                _series_view(f"{sensor}: {label}", [f"/fusion/{quantity}/{sensor}"])
                for sensor in scene.sensors
            ]
            tabs.append(rrb.Vertical(*views, name=quantity))
        tabs.append(
            rrb.Vertical(
                _series_view(
                    "share of each sensor's observed joints whose noise sd hit the cap (0-1)",
                    ["/fusion/capped_share"],
                    axis_y=_range(-0.02, 1.02),
                ),
                _series_view(
                    "share of each sensor's observed joints ruled discontinuous (0-1)",
                    ["/fusion/discontinuous_share"],
                    axis_y=_range(-0.02, 1.02),
                ),
                _series_view(
                    "swap correction per sensor (1 = left/right relabelled)",
                    [f"/fusion/swapped/{s}" for s in scene.sensors],
                    axis_y=_range(-0.1, 1.1),
                ),
                name="flags",
            )
        )
        tabs.append(
            rrb.Vertical(
                _series_view("fused noise sd per joint (cm)", ["/fusion/fused_noise"]),
                _series_view("innovation per joint (cm)", ["/fusion/innovation"]),
                _series_view("fast joints (1 = fast)", ["/fusion/fast"]),
                name="fused",
            )
        )
    if scene.has_truth:
        tabs.append(
            _series_view(
                f"error per joint vs mocap (cm; {scene.focus} shown, the others in the legend)",
                [f"/error/{m}/joints" for m in scene.methods],
                axis_y=_range(0, 30),
            )
        )
    tabs.append(spatial_view(scene, "3D, every source (m)", True))
    names = [getattr(tab, "name", None) for tab in tabs]
    # by index: 0.41 finds an active tab by name only among views, not containers
    chosen = next((k for k, n in enumerate(names) if str(n) == active), 0)
    return rrb.Blueprint(
        rrb.Tabs(*tabs, active_tab=chosen),
        # the plots and the 3D view get the screen; the panels are one click away
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(timeline="frame", state="collapsed", play_state="following"),
    )
