"""Capture import (``selfpose import``): a recording in the layout a sensor or a data set
ships becomes a BOP scene (docs/architecture.md §3, §5).

One module per source format (:mod:`.sevenscenes`, :mod:`.tum`, :mod:`.realsense`,
:mod:`.azure`, :mod:`.folder`), each giving a :class:`~selfpose.capture.frames.Capture`;
:mod:`.formats` picks the reader, :mod:`.register` reprojects colour into the depth camera
and :mod:`.writer` writes the scene atomically with its ``import_report.json``.
"""
