"""How joint-frames are chosen for scoring, in a module of its own so the CLI's help can
name the choices without loading the evaluation machinery."""

from __future__ import annotations

from typing import Literal

Scoring = Literal["observed", "common", "all"]
"""A scoring choice, one of `SCORING`'s keys."""

SCORING: dict[str, str] = {
    "observed": "each method where it observed the joint that frame",
    "common": "the joint-frames every evaluated method observed",
    "all": "every estimate, predictions across frames without an observation included",
}
"""Which joint-frames with truth are scored. A filter carries its prediction through frames
without an observation (an occlusion, a lost body), where the raw baselines have no estimate
at all: ``observed`` compares each method on estimates resting on observations and reports
the predictions apart; ``common`` scores every method on the same joint-frames; ``all``
scores whatever a method outputs."""
