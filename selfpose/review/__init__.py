"""``selfpose review``: a local web page over an annotation output (DESIGN.md §5) where a
person accepts or rejects labels frame by frame; the decisions become the ``--selection``
file that the next ``selfpose annotate`` run applies (stage 4, and stage 7 withholds the
rejected labels).

Modules: :mod:`~selfpose.review.output` (what an annotation output holds),
:mod:`~selfpose.review.frames` (per-frame quality records, sorting and filtering),
:mod:`~selfpose.review.selection` (decisions and the selection file),
:mod:`~selfpose.review.session` (review time and the ``review_summary.json`` sidecar),
:mod:`~selfpose.review.images` (overlay and depth-residual images, cached under
``OUT/review/``), :mod:`~selfpose.review.server` (the FastAPI app; page in ``static/``).
"""
