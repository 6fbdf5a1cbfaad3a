"""Files made before a format change keep opening (tests/data/v0.1.0, written by 0.1.0)."""

from __future__ import annotations

import shutil
import tomllib
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

import kinlog
from converters.arrow_file import ArrowReader
from converters.schema import positions_array
from fusion import FusionConfig
from kinlog.cli import app
from kinlog.errors import KinlogError
from kinlog.session.manifest import MANIFEST_NAME, MANIFEST_VERSION, load_manifest

OLD = Path(__file__).resolve().parent / "data" / "v0.1.0"


@pytest.fixture
def old_session(tmp_path: Path) -> Path:
    copy = tmp_path / "session"
    shutil.copytree(OLD / "session", copy)
    return copy


def test_a_010_manifest_has_no_version_and_is_migrated(old_session: Path) -> None:
    raw = tomllib.loads((old_session / MANIFEST_NAME).read_text())
    assert "manifest_version" not in raw  # really the old format
    manifest = load_manifest(old_session)
    assert [s.name for s in manifest.kinects] == ["kinect0", "kinect1"]
    assert manifest.kinlog_version == "0.1.0"


def test_a_010_session_fuses_like_its_own_fused_file(
    old_session: Path, capfd: pytest.CaptureFixture[str]
) -> None:
    """0.1.0 fused both Kinects of an identity-transform session; now an identity transform is
    a placeholder (an uncalibrated sensor, left out with a warning). Marked as given
    extrinsics, the old session fuses exactly as 0.1.0 did, at 0.1.0's fixed q_accel = 1
    and without the bone-length projection (q is adaptive now; pinning its bounds there
    gives the old filter back; the projection acts on every frame, so it is switched off;
    the other new rules do not act on this clean take)."""
    fixed_q = FusionConfig(
        adaptive_q_start=1.0, adaptive_q_min=1.0, adaptive_q_max=1.0, bone_projection=False
    )
    with ArrowReader(OLD / "fused.arrow") as reader:
        before = positions_array(reader.read_all())
    alone = kinlog.open_session(old_session).fuse("default", fixed_q)
    assert "kinect1 is not calibrated and left out of fusion" in capfd.readouterr().err
    assert alone.position.shape == before.shape == (60, 25, 3)
    manifest = old_session / MANIFEST_NAME
    text = manifest.read_text().replace(
        'name = "kinect1"\n', 'name = "kinect1"\ntransform_source = "given"\n'
    )
    manifest.write_text(text)
    both = kinlog.open_session(old_session).fuse("default", fixed_q)
    np.testing.assert_allclose(both.position, before, atol=1e-5)  # float32 on disk
    assert not np.allclose(alone.position, before, atol=1e-5)  # one sensor is not two


def test_saving_writes_the_current_version_and_reads_back(old_session: Path) -> None:
    manifest = load_manifest(old_session)
    manifest.save(old_session)
    raw = tomllib.loads((old_session / MANIFEST_NAME).read_text())
    assert raw["manifest_version"] == MANIFEST_VERSION
    again = load_manifest(old_session)
    assert (again.name, again.reference) == (manifest.name, manifest.reference)
    for a, b in zip(again.sources, manifest.sources, strict=True):
        assert (a.name, a.file, a.clock_offset_ns) == (b.name, b.file, b.clock_offset_ns)
        np.testing.assert_array_equal(a.to_global, b.to_global)


def test_a_newer_manifest_is_refused_in_one_line(old_session: Path) -> None:
    path = old_session / MANIFEST_NAME
    path.write_text(f"manifest_version = {MANIFEST_VERSION + 1}\n" + path.read_text())
    with pytest.raises(KinlogError, match="newer than this kinlog reads"):
        load_manifest(old_session)


def test_inspect_reads_the_old_session_and_its_fused_file(old_session: Path) -> None:
    runner = CliRunner()
    result = runner.invoke(app, ["inspect", str(old_session), "--json"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(app, ["inspect", str(OLD / "fused.arrow"), "--json"])
    assert result.exit_code == 0, result.output
    assert '"frames": 60' in result.output
