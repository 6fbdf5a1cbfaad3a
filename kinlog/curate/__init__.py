"""Dataset curation: every session and capture file under a corpus, measured, flagged, ranked.

``kinlog curate CORPUS -o REPORT.parquet`` runs the pipeline over a whole corpus (NTU RGB+D
alone has 56,880 files) to find the bad items. This module does the work: discovery, the
per-item metrics and flags, Dask orchestration, and the report (Parquet, Markdown, plots).

Items (:func:`discover`): a directory holding ``session.toml`` is one session item (its files
and subfolders are not items of their own); any other file whose suffix a converter reads or
refuses (``converters.registry``: ``.skeleton``, ``.csv``, ``.txt``, ``.json``, ``.c3d``,
``.bvh``, ``.arrow``..., ``.mkv``, ``.xef``) is one file item. A file item whose content no
converter reads is a row with its error; files of other suffixes (README, ROS bags, YAML) are
skipped without being opened and listed as skipped in the Markdown summary and the Parquet
metadata. Hidden files and folders (a leading ``.``: temporary files, staging folders) are
ignored.

Rows: one per file item; one per source (Kinects and mocap) of a session, ``item_id``
``<path>#<source>``; ``path`` is relative to CORPUS. A session whose manifest does not load is
one error row. ``sha256`` identifies the item: a file's own sha256; for a session, the sha256
of the text ``"<file> <sha256>"`` over ``session.toml`` and the Arrow files its manifest lists,
one line each in manifest order (every row of a session carries it).

Metrics of one stream (a file, or a session source), defined in :func:`stream_metrics` and
the helpers it calls. Motion metrics (bone CV, jitter, swaps) use the stream's main body (the
body id with the most rows, ``kinlog.sync.main_body``), its frames in time order with exact
duplicates dropped, and only joints in state TRACKED (mocap: present):

- ``duration_s``, ``rate_hz``, ``frames``, ``gaps``, ``dropped_frames``: from
  ``kinlog.summary.StreamSummary`` (a gap is an interval over 1.5 median periods; dropped
  frames are the frames missing in the gaps); ``dropped_share`` = dropped / (frames + dropped);
- ``duplicated_frames``: rows whose (device timestamp, body id) equals an earlier row's;
- ``bodies``: distinct body ids; ``body_id_changes``: in time order, each frame's main body is
  the one of its bodies with the most rows in the whole stream (ties: the lowest id); the
  count of consecutive frames whose main body differs (a lost and re-acquired track counts 1);
- ``tracked_share``/``inferred_share``/``missing_share``: over every row and joint;
  ``joint_tracked``/``joint_inferred``/``joint_missing``: per joint, as fixed-size lists in
  Kinect v2 joint order (names in the Parquet metadata); Azure Kinect streams are mapped onto
  it by ``converters.skeletons.joint_map`` as fusion maps them, mocap marker sets (whose joints
  differ per file) have null lists and only the overall shares;
- ``bone_cv``: per bone, std / mean of its length over the frames where both ends are tracked
  (bones with at least MIN_SAMPLES such frames), the median over bones;
- ``jitter_ms2``: per joint, the RMS norm of its acceleration by the three-point second
  difference (``kinlog.evaluate.second_difference``: Delta^2 p / dt^2 on a regular grid) over
  triples of consecutive frames (no gap between them) where the joint is tracked in all three
  (joints with at least MIN_SAMPLES triples), the median over joints, m/s^2;
- ``swap_events``: frames at which left and right labels exchange, relative to the torso: the
  torso's lateral axis u (left minus right joint, averaged over the torso pairs tracked at
  both ends: shoulders, hips) reverses between consecutive frames (u_prev . u < 0: a body
  cannot turn 90 degrees in one frame), or a left/right limb pair's lateral separation
  (p_left - p_right) . u jumps from beyond +SWAP_MARGIN_M to beyond -SWAP_MARGIN_M (or back)
  between consecutive frames: a real crossing passes through the dead band over several
  frames, a label swap skips it. A swapped stretch counts twice (in and out). Needs the
  model's torso and left/right pairs (Kinect v2, Azure Kinect), null otherwise;

Session metrics: ``disagreement_m`` (Kinect rows but the reference): on the sync grid, in the
global frame after the manifest's ``to_global``, the median distance between the sensor's
joints and the reference's where both are tracked; ``mocap_error_cm`` (Kinect rows of a
session with mocap): ``kinlog.evaluate.evaluate`` of the fused MOCAP_METHOD, its mean 3D error
over the evaluation joints.

Flags (:data:`RULES`, thresholds below): ``short``, ``low_tracking``, ``many_gaps``,
``jittery``, ``bone_unstable``, ``swaps``, ``disagreement``, ``mocap_error``; ``error`` for a
row whose item or source failed (its message in ``error``, no other flag), ``duplicate`` for
every row of an item whose sha256 equals an earlier item's (by path order; ``duplicate_of``
names it). ``badness`` ranks the worst items first: ERROR_WEIGHT for an error, plus one per
other flag, plus (1 - tracked share), so errors come first, then the most flags, ties broken
by the poorest tracking.

Orchestration (:func:`curate`): one Dask task per item (:func:`curate_item`, which never
raises: a failure is an error row; a worker that dies, e.g. by a segfault, surfaces as the
future's exception and becomes an error row too). Finished rows are flushed as Parquet part
files into ``REPORT.parquet.parts/`` every FLUSH_ITEMS items or FLUSH_S seconds and on any
interruption (Ctrl-C, an exception), so an interrupted run loses only the items in flight
(a killed client also the last FLUSH_S seconds). A run reads the existing report and parts
back first, and skips every item whose sha256 equals the stored one (the task hashes the item
and returns at once); an item whose sha256 is unknown (unreadable, or its worker died) is
computed again. At the end the report is rewritten atomically from the kept and new rows
(items no longer in the corpus are dropped), the Markdown summary and plots beside it, and the
parts removed."""
