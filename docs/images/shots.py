"""Make the screenshots of ``docs/images`` from ``kinlog demo``'s recording.

    kinlog demo                                   # ./demo.rrd, sessions in ./kinlog-demo/
    python docs/images/shots.py kinlog-demo/walk_circle demo.rrd docs/images

For each tab shown (overview, trust) it saves the recording's default blueprint with that
tab active as a ``.rbl`` and renders ``demo.rrd`` with it in the real viewer, headless
(``viewer-shot``, from the project's shared checks), then shrinks the PNG to 1600 px wide
and 128 colours (under 300 KB).
"""

from __future__ import annotations

import subprocess
import sys
import tempfile
from pathlib import Path

from PIL import Image

from kinlog.record.blueprint import blueprint
from kinlog.record.recorder import NOISE_SD_CAP_CM, RecordOptions, scene_of
from kinlog.session.directory import open_session

VIEWER_SHOT = Path("/work/shared/checks/viewer-shot")
TABS = {"overview": "record_overview.png", "trust": "record_trust.png"}


def main() -> None:
    session_dir, rrd, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
    options = RecordOptions(methods=("default", "average", "centre"))
    scene = scene_of(open_session(session_dir), options, has_truth=True)
    with tempfile.TemporaryDirectory() as tmp:
        for tab, name in TABS.items():
            layout = Path(tmp) / f"{tab}.rbl"
            blueprint(scene, NOISE_SD_CAP_CM, active=tab).save("kinlog", layout)
            raw = Path(tmp) / name
            # --port auto: a fresh viewer even when another one listens on 9876
            shot = [str(VIEWER_SHOT), str(rrd), str(layout), "--port", "auto", "-o", str(raw)]
            subprocess.run(shot, check=True)
            with Image.open(raw) as image:  # a dark UI: 128 colours keep it sharp and small
                small = image.convert("RGB").resize((1600, 900), Image.LANCZOS)
                small.quantize(128, dither=Image.Dither.NONE).save(out / name, optimize=True)
            print(out / name)


if __name__ == "__main__":
    main()
