"""Markers as joints: each fused joint as a weighted mean of named mocap points.

A marker-only capture (Motive markers, C3D labels) serves as ground truth once every joint
the evaluation needs is defined from markers, e.g. a knee as the mean of its lateral and
medial markers. A mocap source's ``joint_map`` in ``session.toml`` says how, per fused joint:

    [sources.joint_map]
    KneeLeft = { "LKNE" = 0.5, "LKNEM" = 0.5 }   # weighted mean of markers
    AnkleLeft = "LANK"                            # one marker, bone or joint
    # or the whole map by name:  joint_map = "motive_skeleton"

Names match exactly or, failing that, after the last ``:`` (``Skeleton 001:LShin`` matches
``LShin``), so subject prefixes need not be spelled out. Weights are normalised. A joint
whose points are not all present in a frame is missing there, never a partial mean.
"""

from __future__ import annotations

import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from kinlog.errors import KinlogError
from kinlog.session.blocks import finite_xyz

Recipe = dict[str, float]

# Motive's default skeleton bones (Baseline and Conventional marker sets) onto Kinect v2. A
# bone's exported position is its proximal joint: LShin's is the knee, LFoot's the ankle.
# Motive has no finger bones, so the hand tips and thumbs stay unmapped (not evaluated);
# SpineShoulder takes Chest, whose origin sits a few cm below the Kinect joint.
MOTIVE_SKELETON: dict[str, str] = {
    "SpineBase": "Hip",
    "SpineMid": "Ab",
    "SpineShoulder": "Chest",
    "Neck": "Neck",
    "Head": "Head",
    "ShoulderLeft": "LUArm",
    "ElbowLeft": "LFArm",
    "WristLeft": "LHand",
    "ShoulderRight": "RUArm",
    "ElbowRight": "RFArm",
    "WristRight": "RHand",
    "HipLeft": "LThigh",
    "KneeLeft": "LShin",
    "AnkleLeft": "LFoot",
    "FootLeft": "LToe",
    "HipRight": "RThigh",
    "KneeRight": "RShin",
    "AnkleRight": "RFoot",
    "FootRight": "RToe",
}
BUILTIN: dict[str, Mapping[str, str]] = {"motive_skeleton": MOTIVE_SKELETON}


@dataclass(frozen=True)
class MarkerMapping:
    """Per fused joint, the weighted mocap points that make it (absent: same-name joint)."""

    recipes: dict[str, Recipe]

    @classmethod
    def parse(cls, joint_map: object, where: str) -> MarkerMapping:
        """From a manifest ``joint_map``: a built-in name, or joint -> name | {name: weight}."""
        if isinstance(joint_map, str):
            if joint_map not in BUILTIN:
                raise KinlogError(
                    f"{where}: unknown built-in joint_map {joint_map!r}; "
                    f"known: {', '.join(BUILTIN)}"
                )
            joint_map = dict(BUILTIN[joint_map])
        if not isinstance(joint_map, Mapping):
            raise KinlogError(f"{where}: joint_map must be a table or a built-in name")
        recipes = {}
        for joint, value in joint_map.items():
            recipe = {value: 1.0} if isinstance(value, str) else value
            weights_ok = isinstance(recipe, Mapping) and all(
                isinstance(w, int | float) and w > 0 for w in recipe.values()
            )
            if not recipe or not weights_ok:
                raise KinlogError(
                    f"{where}: joint_map.{joint} must be a name or a table of "
                    "names to positive weights"
                )
            total = float(sum(recipe.values()))
            recipes[str(joint)] = {str(k): float(w) / total for k, w in recipe.items()}
        return cls(recipes)

    @classmethod
    def load(cls, path: Path) -> MarkerMapping:
        """A mapping from a TOML file (a ``[joint_map]`` table or the table itself)."""
        try:
            doc = tomllib.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
            raise KinlogError(f"{path}: cannot read joint mapping: {err}") from err
        return cls.parse(doc.get("joint_map", doc), str(path))

    def weights(self, fused: list[str], mocap: list[str]) -> np.ndarray:
        """(J_fused, J_mocap) weight matrix; an all-zero row is a joint without truth."""
        index = _name_index(mocap)
        out = np.zeros((len(fused), len(mocap)))
        for j, joint in enumerate(fused):
            recipe = self.recipes.get(joint)
            if recipe is None:
                if joint in index:
                    out[j, index[joint]] = 1.0
                continue
            missing = [n for n in recipe if n not in index]
            if missing:
                raise KinlogError(f"joint_map.{joint}: mocap has no point {missing[0]!r}")
            for name, weight in recipe.items():
                out[j, index[name]] += weight
        return out


def _name_index(names: list[str]) -> dict[str, int]:
    """Exact names, plus each name's part after its last ':' where that part is unique."""
    index = {n: i for i, n in enumerate(names)}
    short: dict[str, list[int]] = {}
    for i, n in enumerate(names):
        short.setdefault(n.rsplit(":", 1)[-1], []).append(i)
    for name, where in short.items():
        if len(where) == 1:
            index.setdefault(name, where[0])
    return index


def apply_weights(weights: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """(n, J_fused, 3) from (n, J_mocap, 3): weighted means, NaN unless every point is there.

    NaN propagates through the sum for a used point that is missing (weight > 0); unused
    points (weight 0) are masked out first so their NaN cannot leak in.
    """
    picked = _selection(weights)
    if picked is not None:  # each joint is one point as it is: a gather, no arithmetic
        out = positions[:, np.maximum(picked, 0)]
        out[:, picked < 0] = np.nan
        out[~finite_xyz(out)] = np.nan
        return out
    used = weights > 0
    out = np.einsum("fm,nmc->nfc", weights, np.nan_to_num(positions))
    missing = np.asarray(np.einsum("fm,nm->nf", used, ~np.isfinite(positions).all(axis=2)) > 0)
    unmapped = np.asarray(~used.any(axis=1))
    out[missing | unmapped[None, :]] = np.nan
    return out


def _selection(weights: np.ndarray) -> np.ndarray | None:
    """(J_fused,) the one mocap point each fused joint is (weight exactly 1; -1: none), when
    the map is such a selection (same names, or renames only), else None. Then the weighted
    mean is that point itself, bit for bit, and taking it costs a gather instead of a sum
    over every mocap point of every frame."""
    nonzero = weights != 0
    if (nonzero.sum(axis=1) > 1).any() or not (weights[nonzero] == 1.0).all():
        return None
    return np.where(nonzero.any(axis=1), nonzero.argmax(axis=1), -1)
