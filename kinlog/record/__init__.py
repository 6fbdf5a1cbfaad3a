"""Record a session to a Rerun ``.rrd``: what each Kinect saw, what the filter believed and why.

Layout (DESIGN.md "Rerun layout"; the contract of ``kinlog record``):

- timelines ``frame`` (fusion grid index) and ``time`` (session clock: a ``timestamp`` when
  it is Unix time, otherwise a ``duration`` from the session start);
- ``world``: static ``ViewCoordinates`` of the global frame and one ``AnnotationContext``
  whose classes carry joint names and bones, so the viewer draws skeletons;
- ``world/<sensor>/skeleton`` (Points3D, keypoint ids, one class per source),
  ``world/<sensor>/camera`` (static pose and Kinect v2 depth frustum),
  ``world/fused/skeleton`` (the primary method), ``world/methods/<method>/skeleton`` (the
  others), ``world/mocap/skeleton`` at the mocap's own rate on ``time`` only;
- diagnostics, one Scalars entity per quantity and sensor with one named series per joint:
  ``fusion/{d2,likelihood,vote,likelihood_noise,noise,theta,tracking_state}/<sensor>``
  (``theta``: the vote threshold used), ``fusion/swapped/<sensor>`` (1 when swap correction
  relabelled that sensor), and per joint ``fusion/fast``, ``fusion/fused_noise``,
  ``fusion/innovation`` (norm, m);
- ``error/<method>``: per joint plus ``mean`` (over the evaluation joints), cm, with mocap.

Everything is buffered per chunk of frames and sent with ``send_columns`` (one call per entity
and chunk, ~100x faster than ``rr.log`` per frame), so memory stays bounded by the chunk."""
