"""The notebook API: an opened capture session with the calls a researcher makes from Python.

``kinlog.open_session(DIR)`` returns a `Capture`; its calls read the session and compute in
memory, and only the ones that say so write to disk (`Capture.record`, `Capture.export`).
The pipeline's own `kinlog.session.directory.Session` stays behind it (``capture.session``)
for code that needs the internals.

    capture = kinlog.open_session("lab1")
    fused = capture.fuse("default")                 # FusedResult: named arrays in memory
    fused.position.shape                             # (frames, joints, 3), metres
    fused.to_pandas()                                # one row per frame and joint
    capture.evaluate(["default", "centre"]).methods  # needs mocap in the session
    capture.record("lab1.rrd")                       # the Rerun recording
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from converters.schema import StreamMeta
from fusion import FusionConfig
from kinlog.io.result import FusedCollector, FusedResult
from kinlog.session.directory import Session, SessionBlock
from kinlog.session.floor import Floor

if TYPE_CHECKING:
    from kinlog.evaluate.run import Evaluation
    from kinlog.record.recorder import RecordSummary


class Capture:
    """An opened capture session (see the module docstring)."""

    def __init__(self, directory: str | Path) -> None:
        self.session = Session(directory)
        """The pipeline's session object: manifest, sources, sync plan, fusion methods."""

    def __repr__(self) -> str:
        return f"Capture({str(self.session.directory)!r})"

    @property
    def name(self) -> str:
        """The session's name (its manifest's)."""
        return self.session.manifest.name

    @property
    def directory(self) -> Path:
        """The session directory."""
        return self.session.directory

    @property
    def sensors(self) -> list[str]:
        """The Kinects' names, in manifest order (the sensor axis of every S-sized array)."""
        return [s.name for s in self.session.manifest.kinects]

    @property
    def mocap(self) -> list[str]:
        """The mocap sources' names."""
        return [s.name for s in self.session.manifest.mocap]

    @property
    def joints(self) -> tuple[str, ...]:
        """The fused skeleton's joint names (the J axis)."""
        return self.session.skeleton.joints

    @property
    def calibrated(self) -> bool:
        """Whether the Kinects share one frame (one Kinect, or extrinsics in the manifest)."""
        return self.session.calibrated

    def sync_report(self, body: int | None = None) -> dict[str, object]:
        """How every Kinect's rows land on the reference's grid (``kinlog sync --json``)."""
        return self.session.plan(body).report()

    def floor(self) -> Floor | None:
        """The floor plane and up axis in the session's frame, or None (no feet seen)."""
        return self.session.floor()

    def fuse(
        self,
        method: str = "default",
        config: FusionConfig | None = None,
        body: int | None = None,
        diagnostics: bool = False,
    ) -> FusedResult:
        """Fuse the session with ``method`` and keep every frame in memory: the fused state as
        named arrays, with every per-observation diagnostic when ``diagnostics`` (for an
        hour of capture prefer `run`, which streams)."""
        session = self.session
        plan = session.plan(body)
        reference = session.source(session.manifest.reference)[0]
        meta = StreamMeta(
            skeleton=session.skeleton,
            coordinates=reference.coordinates,
            source_format="kinlog_fused",
            source_file=str(session.directory),
            source_sha256="",
            converter="kinlog.api.Capture.fuse",
            rate_hz=plan.grid.rate_hz,
        )
        collector = FusedCollector(method, meta, self.sensors, diagnostics)
        for block in session.run(method, config, plan):
            collector.add_block(block.start, block.arrays[method])
        return collector.result()

    def run(
        self,
        methods: Sequence[str] | Mapping[str, FusionConfig] | str = "default",
        config: FusionConfig | None = None,
        body: int | None = None,
    ) -> Iterator[SessionBlock]:
        """Stream every method's results, a block of grid frames at a time (memory flat in
        session length): `kinlog.session.directory.Session.run`."""
        return self.session.run(methods, config, self.session.plan(body))

    def evaluate(
        self,
        methods: Sequence[str] = (),
        config: FusionConfig | None = None,
        mocap: str | None = None,
        body: int | None = None,
    ) -> Evaluation:
        """Score ``methods`` (default: all) against the session's mocap: 3D error, PCK,
        jitter, bone-length std (``kinlog evaluate``)."""
        from kinlog.evaluate.run import EvalOptions, evaluate

        options = EvalOptions(mocap=mocap, body=body)
        return evaluate([self.session], methods, options=options, base=config)

    def record(
        self,
        path: str | Path,
        methods: Sequence[str] = ("default",),
        config: FusionConfig | None = None,
        diagnostics: bool = True,
    ) -> RecordSummary:
        """Write the Rerun recording of the session to ``path`` (``kinlog record``); the
        first method is logged with every diagnostic, the others with skeleton and error."""
        from kinlog.evaluate.truth import mocap_truth
        from kinlog.record.recorder import RecordOptions, record_session

        options = RecordOptions(
            methods=tuple(methods), config=config or FusionConfig(), diagnostics=diagnostics
        )
        truth = mocap_truth(self.session) if self.session.manifest.mocap else None
        return record_session(self.session, Path(path), options, truth=truth)

    def export(self, folder: str | Path, method: str = "default") -> dict[str, object]:
        """Write the Parquet export (sources, fused stream, diagnostics) into ``folder``."""
        from kinlog.io.export import export_parquet

        return export_parquet(self.session, Path(folder), method)


def open_session(directory: str | Path) -> Capture:
    """Open a session directory for analysis (validates the manifest; sources load on first
    use)."""
    return Capture(directory)


def create_session(
    directory: str | Path,
    kinects: Sequence[tuple[str, str | Path]],
    mocap: Sequence[tuple[str, str | Path]] = (),
    reference: str | None = None,
    calibration: str | Path | None = None,
    name: str | None = None,
) -> Capture:
    """Convert capture files into a new session directory (``kinlog session create``) and
    open it. ``kinects`` and ``mocap`` are (name, file) pairs, any format kinlog reads."""
    from kinlog.session.directory import create_session as create

    create(
        directory,
        [(n, Path(p)) for n, p in kinects],
        [(n, Path(p)) for n, p in mocap],
        reference,
        None if calibration is None else Path(calibration),
        name,
    )
    return Capture(directory)
