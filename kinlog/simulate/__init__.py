"""Simulated multi-Kinect sessions: a true motion seen by N Kinect v2 sensors on an arc.

The rig (:class:`Rig`) stands N Kinects on an arc around the subject, the centre one (the
reference) in front of the subject's starting direction, each aiming at the subject's
centre. Each Kinect samples the true joints at 30 Hz and reports them in its own camera
frame and on its own clock, with the failures of :class:`SensorModel` (every one a switch
with documented parameters):

- field of view and range: joints outside are not tracked; a body mostly outside is lost;
- depth-dependent noise along the viewing ray and across it, and a slow per-joint bias;
- self-occlusion: the ray from the camera to a joint tested against capsules of the other
  limbs and the torso; an occluded joint is reported inferred with a Kinect-like error;
- left/right label swaps while the subject faces away from the sensor;
- whole-body losses (no rows, then a new body id), dropped frames, clock offset and jitter.

:func:`simulate_session` writes a session directory (``session.toml``, one kinlog Arrow
file per source, the mocap holding the true joints at 120 Hz) and ``truth/``: the sensor
poses, clock offsets, the simulation's parameters and per-frame failure flags. Everything is
vectorised over frames and joints and seeded (numpy Generators, one stream per sensor and
failure, so turning one failure off leaves the others' draws unchanged)."""
