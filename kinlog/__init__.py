"""kinlog: multi-sensor skeleton capture, from capture files to fused, logged recordings.

The notebook API: ``kinlog.open_session(DIR)`` gives a session whose ``frames()`` yields
``fusion.FrameGroup``s on the reference grid and whose ``fuse(method)`` runs fusion over them.
"""

from kinlog.session.directory import Session, create_session, open_session

__all__ = ["Session", "create_session", "open_session"]
