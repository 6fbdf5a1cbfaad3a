"""Evaluation against mocap: ground truth on the fusion grid, errors per method, tables.

The frame contract (docs/design.md): mocap is never on the fusion grid. :class:`MocapTruth`
resamples it onto the fused timestamps, linearly, after adding its ``clock_offset_ns`` and
applying its ``to_global``; a grid time whose bracketing mocap samples lie more than 50 ms
apart, that
falls outside the mocap's span, or where either bracketing sample of a joint is missing, has
no truth for that joint and is not evaluated. Fused joints are made from mocap points by the
manifest's ``joint_map`` (``kinlog.session.markers``: a point, a weighted mean of markers, or the
same name); a fused joint without points behind it is not evaluated, and reported.

:class:`SessionEvaluator` prepares a session once (sync plan, truth, the optional one-shot
rigid alignment) and evaluates any set of methods and configs over it: every method is fused
once, all in lockstep over one plan, a chunk of grid frames at a time, and folded into
per-joint and per-bone moments, so memory holds one chunk's frames and mocap rows, never the
session's (only Fig. 2's joint keeps its trajectory, frames x 3).

Metrics (per joint and over the evaluation joints, joint-frames pooled):
- 3D error: Euclidean distance estimate - truth, cm: mean, std (population), RMSE;
- PCK@5 / PCK@10: share of evaluated joint-frames with an error <= 5 / 10 cm;
- jitter: mean norm of the estimate's acceleration, m/s^2, by the three-point second
  difference 2 ((p+ - p) / dt+ - (p - p-) / dt-) / (dt+ + dt-) over consecutive grid frames
  (Delta^2 p / dt^2 on a regular grid). Physical units make it independent of the frame rate
  and comparable with the truth's own value (reported beside), which is the motion's share:
  the excess over it is the shake a method adds. It needs no mocap, so it counts every frame;
- bone std: per bone among the evaluation joints, the std of its length over the frames
  where the estimate has both ends, cm, averaged over those bones (a rigid body has 0);
- coverage: evaluated joint-frames / joint-frames with truth (a method without an estimate
  where mocap has one is not scored there, and coverage shows it)."""
