"""Sessions: a directory of converted sources plus ``session.toml``, on one clock and in one
frame. The manifest (``manifest``), sync onto the reference's grid (``sync``), clock offsets
(``clock``), body association across sensors and time (``association``), calibration from
the skeletons (``calibration``), marker-to-joint maps for mocap (``markers``) and the opened
session that ties them together (``directory``)."""
