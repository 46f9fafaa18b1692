"""The annotation module: seven stages that turn a raw RGB-D sequence of known objects into
pseudo-labels (docs/architecture.md §1). One module per stage; each ``run_*`` function reads and
writes versioned Parquet tables (``selfpose.io.store``) and returns a small JSON-able record.
The stage graph is declared once (:mod:`selfpose.annotate.stages`); the Prefect tasks
(``selfpose/tasks/annotate.py``) and the plain runner (:mod:`selfpose.annotate.pipeline`) both
execute it.
"""
