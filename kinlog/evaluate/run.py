"""Evaluation of fusion methods against mocap, session by session (see ``kinlog.evaluate`` for
the metrics and the frame contract)."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Any

import numpy as np

from fusion import METHOD_NAMES, BlockResult, FusionConfig, StepResult
from kinlog.errors import KinlogError
from kinlog.evaluate.metrics import MethodMetrics, MethodTrace, json_number, mean_metrics
from kinlog.evaluate.scoring import SCORING, Scoring
from kinlog.evaluate.tables import _pct, format_cell, method_table, motion_table
from kinlog.evaluate.truth import MAX_GAP_NS, Alignment, MocapTruth, RigidFit, mocap_truth
from kinlog.session.blocks import finite_xyz
from kinlog.session.calibration import calibration_error
from kinlog.session.directory import CHUNK_FRAMES, Session
from kinlog.session.sync import SyncPlan, coverage_line

PAPER_METHODS: tuple[str, ...] = (
    "default",
    "default_noswap",
    "paper",
    "centre",
    "centre_kf",
    "average",
    "confidence_average",
    "gated",
    "smoothed",
)
"""the method's (docs/method.md) full list of method names, in its order."""






def method_names(requested: Sequence[str] | None = None) -> tuple[str, ...]:
    """The methods to evaluate: ``requested`` (comma-separated entries allowed), checked, or
    every implemented method in the method's (docs/method.md) order."""
    if not requested:
        order = {m: i for i, m in enumerate(PAPER_METHODS)}
        return tuple(sorted(METHOD_NAMES, key=lambda m: order.get(m, len(order))))
    names = tuple(dict.fromkeys(m for value in requested for m in value.split(",") if m))
    for name in names:
        if name not in METHOD_NAMES:
            raise KinlogError(f"unknown method {name!r}; known: {', '.join(METHOD_NAMES)}")
    return names


@dataclass(frozen=True)
class EvalOptions:
    """How a session is evaluated."""

    mocap: str | None = None  # mocap source name (default: the first)
    align_to: str | None = None  # method whose estimate the one-shot alignment fits; None: none
    joint: str | None = None  # joint whose trajectory is kept for Fig. 2
    body: int | None = None  # body to fuse, as `Session.plan` takes it (default: the main one)
    max_gap_ns: int = MAX_GAP_NS
    chunk: int = CHUNK_FRAMES  # grid frames per chunk
    scoring: Scoring = "observed"  # which joint-frames are scored (see `SCORING`)


@dataclass(frozen=True)
class Trajectory:
    """One joint over time, truth and each method (Fig. 2)."""

    joint: str
    times_s: np.ndarray  # (frames,) from the grid's start
    truth: np.ndarray  # (frames, 3)
    methods: dict[str, np.ndarray]  # (frames, 3) each
    observed: np.ndarray | None = None
    """(frames,) bool: some sensor saw the joint (else the filters only predicted it)."""


@dataclass(frozen=True)
class SessionEvaluation:
    """Every method over one session ("motion")."""

    name: str
    frames: int
    frames_evaluated: int  # grid frames where some evaluation joint has truth
    methods: dict[str, MethodMetrics]
    ground_truth: MethodMetrics  # the truth scored against itself: its jitter and bone std
    alignment: Alignment | None
    mocap: str
    unmapped: list[str]
    trajectory: Trajectory | None
    calibration_error: dict[str, dict[str, float]] | None = None  # against truth/, if any
    coverage: dict[str, Any] | None = None  # observed share of the mocap's span (the take)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready, without the trajectory."""
        return {
            "frames": self.frames,
            "calibration_error": self.calibration_error,
            "frames_evaluated": self.frames_evaluated,
            "coverage": self.coverage,
            "mocap": self.mocap,
            "unmapped": self.unmapped,
            "alignment": None if self.alignment is None else self.alignment.to_dict(),
            "ground_truth": {
                "jitter_ms2": json_number(self.ground_truth.overall.jitter_ms2),
                "bone_std_cm": json_number(self.ground_truth.bone_std_cm),
            },
            "methods": {m: r.to_dict() for m, r in self.methods.items()},
        }


def observed_joints(result: StepResult | BlockResult) -> np.ndarray:
    """(J,) bool, or (n, J) for a block: the method had an observation of the joint in this
    frame (one of its sensors has a noise, even an infinite one for a gated-out observation,
    or its combined measurement is finite, as for the raw baselines, which report no
    noise)."""
    return ~np.isnan(result.noise).all(axis=-2) | finite_xyz(result.fused_measurement)


def fused_chunks(
    session: Session, plan: SyncPlan, configs: Mapping[str, FusionConfig], chunk: int
) -> Iterator[tuple[int, np.ndarray, dict[str, tuple[np.ndarray, np.ndarray]]]]:
    """``(start, times_ns (n,), {method: (positions (n, J, 3), observed (n, J))})`` of every
    method in ``configs``, fused in lockstep by `Session.run`, n <= chunk grid frames at a
    time (a smoothing method's estimates are its smoothed ones)."""
    for block in session.run(configs, plan=plan, chunk=chunk):
        yield (
            block.start,
            block.t_ns,
            {m: (out.position, observed_joints(out)) for m, out in block.arrays.items()},
        )


class SessionEvaluator:
    """A session prepared once (plan, truth, alignment), evaluated for any methods and configs:
    ``kinlog tune`` reuses one per session across its whole grid."""

    def __init__(
        self,
        session: Session,
        options: EvalOptions = EvalOptions(),
        align_config: FusionConfig | None = None,
    ) -> None:
        self.session, self.options = session, options
        self.skeleton = session.skeleton
        self.plan = session.plan(options.body)
        truth = mocap_truth(session, options.mocap, options.max_gap_ns)
        evaluation = np.array(self.skeleton.evaluation, dtype=np.int64)
        self.joints = evaluation[truth.mapped[evaluation]]
        if not len(self.joints):
            raise KinlogError(
                f"session {session.manifest.name!r}: no evaluation joint has a "
                f"partner in mocap {truth.name!r}"
            )
        in_evaluation = set(self.skeleton.evaluation)
        self.bones = np.array(
            [b for b in self.skeleton.bones if set(b) <= in_evaluation], dtype=np.int64
        ).reshape(-1, 2)
        self.traced = self._traced_joint(truth)
        self.alignment = None
        if options.align_to is not None:
            self.alignment = self._fit(truth, options.align_to, align_config or FusionConfig())
            truth = truth.aligned(self.alignment.matrix)
        self.truth = truth

    def _traced_joint(self, truth: MocapTruth) -> int | None:
        name = self.options.joint
        if name is None:
            return None
        try:
            joint = self.skeleton.index(name)
        except KeyError:
            raise KinlogError(
                f"unknown joint {name!r}; the fused skeleton {self.skeleton.name!r}"
                f" has {', '.join(self.skeleton.joints)}"
            ) from None
        if not truth.mapped[joint]:
            raise KinlogError(f"joint {name!r} has no partner in mocap {truth.name!r}")
        return joint

    def _fit(self, truth: MocapTruth, method: str, config: FusionConfig) -> Alignment:
        """One rigid transform, mocap onto ``method``'s estimate, over every frame and
        evaluation joint the method observed (its predictions across gaps could be far off);
        fitted once, never per frame."""
        method_names([method])
        fit = RigidFit()
        for _, times, fused in fused_chunks(
            self.session, self.plan, {method: config}, self.options.chunk
        ):
            estimate, observed = fused[method]
            seen = np.where(observed[..., None], estimate, np.nan)
            fit.add(truth(times)[:, self.joints], seen[:, self.joints])
        return fit.solve(method)

    def run(self, configs: Mapping[str, FusionConfig]) -> SessionEvaluation:
        """Fuse each method of ``configs`` (name -> its config) once, in lockstep, and score."""
        frames = self.plan.grid.frames
        traces = {m: MethodTrace(self.joints, self.bones, self.traced, frames) for m in configs}
        truth_trace = MethodTrace(self.joints, self.bones, self.traced, frames)
        seen = np.zeros(frames, dtype=bool)  # the traced joint observed by some sensor
        for start, times, fused in fused_chunks(
            self.session, self.plan, configs, self.options.chunk
        ):
            truth = self.truth(times)
            everywhere = np.ones(truth.shape[:2], dtype=bool)
            truth_trace.add(start, times, truth, everywhere, everywhere, truth)
            common = np.logical_and.reduce([observed for _, observed in fused.values()])
            if self.traced is not None:
                seen[start : start + len(times)] = np.logical_or.reduce(
                    [observed[:, self.traced] for _, observed in fused.values()]
                )
            for m, trace in traces.items():
                estimate, observed = fused[m]
                scored = {"observed": observed, "common": common, "all": everywhere}
                trace.add(start, times, estimate, observed, scored[self.options.scoring], truth)
        return SessionEvaluation(
            name=self.session.manifest.name,
            frames=frames,
            frames_evaluated=truth_trace.frames_with_truth,
            methods={m: t.metrics(self.skeleton) for m, t in traces.items()},
            ground_truth=truth_trace.metrics(self.skeleton),
            alignment=self.alignment,
            mocap=self.truth.name,
            unmapped=self.truth.unmapped,
            trajectory=self._trajectory(traces, truth_trace, seen),
            calibration_error=calibration_error(self.session),
            coverage=self.session.coverage(self.plan),
        )

    def _trajectory(
        self, traces: Mapping[str, MethodTrace], truth_trace: MethodTrace, seen: np.ndarray
    ) -> Trajectory | None:
        if self.traced is None or truth_trace.trajectory is None:
            return None
        times = self.plan.grid.times()
        return Trajectory(
            self.skeleton.joints[self.traced],
            (times - self.plan.grid.anchor_ns) / 1e9,
            truth_trace.trajectory,
            {m: t.trajectory for m, t in traces.items() if t.trajectory is not None},
            seen,
        )


@dataclass(frozen=True)
class Evaluation:
    """Sessions ("motions") evaluated with the same methods, and their aggregate."""

    sessions: list[SessionEvaluation]
    scoring: Scoring = "observed"  # which joint-frames were scored (see `SCORING`)

    @cached_property
    def methods(self) -> dict[str, MethodMetrics]:
        """Each method's metrics averaged over the sessions."""
        names = list(self.sessions[0].methods)
        return {m: mean_metrics([s.methods[m] for s in self.sessions]) for m in names}

    def to_dict(self) -> dict[str, Any]:
        """The ``kinlog evaluate --json`` document."""
        return {
            "methods": {m: r.to_dict() for m, r in self.methods.items()},
            "missing": [],  # kept for scripts: every method of the method notes is built
            "alignment": {
                s.name: None if s.alignment is None else s.alignment.to_dict()
                for s in self.sessions
            },
            "scoring": self.scoring,
            "sessions": {s.name: s.to_dict() for s in self.sessions},
        }

    def to_markdown(self) -> str:
        """The method table (averaged over motions when several), a per-motion table of mean
        errors when several, and footnotes: missing methods, predicted-only joint-frames, each
        session's truth, alignment and unmapped joints."""
        title = (
            f"Mean over {len(self.sessions)} motions"
            if len(self.sessions) > 1
            else f"Session {self.sessions[0].name}"
        )
        parts = [f"**{title}** (errors over the evaluation joints)\n", method_table(self.methods)]
        if len(self.sessions) > 1:
            parts += ["\n**Mean error (cm) per motion**\n", motion_table(self.sessions)]
        parts.append("\n" + "\n".join(self._footnotes()))
        return "\n".join(parts)

    def _footnotes(self) -> list[str]:
        notes = [f"- scored: {SCORING[self.scoring]}"]
        coasting = [
            f"{m} {_pct(r.predicted.coverage)} at {format_cell(r.predicted.mean_cm)} cm"
            for m, r in self.methods.items()
            if r.predicted.samples
        ]
        if coasting:
            notes.append(
                "- joint-frames with no observation, only the method's prediction (share of the "
                f"joint-frames with truth, mean error): {', '.join(coasting)}"
            )
        for s in self.sessions:
            truth = s.ground_truth
            notes.append(
                f"- {s.name}: truth from mocap source `{s.mocap}` on {s.frames_evaluated} of "
                f"{s.frames} grid frames; the truth's own jitter "
                f"{format_cell(truth.overall.jitter_ms2)} m/s^2 and bone std "
                f"{format_cell(truth.bone_std_cm, 3)} cm (the motion's and the mocap's share)"
            )
            covered = coverage_line(s.coverage)
            if covered:
                notes.append(f"  - {covered}")
            if s.alignment is not None:
                a = s.alignment
                shift = ", ".join(f"{v:.4f}" for v in a.matrix[:3, 3])
                notes.append(
                    f"  - aligned once to `{a.reference}`: rotation "
                    f"{a.rotation_deg:.3f} deg, translation ({shift}) m, residual "
                    f"{a.residual_cm:.2f} cm over {a.pairs} joint-frames"
                )
            if s.unmapped:
                notes.append(f"  - no mocap points, not evaluated: {', '.join(s.unmapped)}")
            if s.calibration_error:
                worst = max(s.calibration_error.values(), key=lambda e: e["rotation_deg"])
                notes.append(
                    f"  - calibration against truth/: worst sensor {worst['rotation_deg']:.3f} "
                    f"deg, {100 * worst['translation_m']:.2f} cm"
                )
        return notes


def session_evaluators(
    sessions: Sequence[Session],
    options: EvalOptions = EvalOptions(),
    align_config: FusionConfig | None = None,
) -> list[SessionEvaluator]:
    """One evaluator per session (each a motion, so their names must differ); the trajectory
    of ``options.joint`` is kept for the first session only."""
    if not sessions:
        raise KinlogError("give at least one session to evaluate")
    names = [s.manifest.name for s in sessions]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise KinlogError(f"two sessions are both named {twice[0]!r}; motions need distinct names")
    return [
        SessionEvaluator(s, options if i == 0 else replace(options, joint=None), align_config)
        for i, s in enumerate(sessions)
    ]


def evaluate(
    sessions: Sequence[Session],
    methods: Sequence[str] = (),
    configs: Mapping[str, FusionConfig] | None = None,
    options: EvalOptions = EvalOptions(),
    base: FusionConfig | None = None,
    on_session: Callable[[int], None] | None = None,
) -> Evaluation:
    """Evaluate ``methods`` (default: all implemented) on every session, each method with
    ``configs[method]``, else ``base`` (default ``FusionConfig()``); the alignment reference's
    estimate likewise. ``on_session(done)`` is called after each session (progress)."""
    configs, base = configs or {}, base or FusionConfig()
    chosen = {m: configs.get(m, base) for m in method_names(methods)}
    align_config = configs.get(options.align_to or "", base)
    evaluators = session_evaluators(sessions, options, align_config)
    results = []
    for done, evaluator in enumerate(evaluators, 1):
        results.append(evaluator.run(chosen))
        if on_session is not None:
            on_session(done)
    return Evaluation(results, options.scoring)
