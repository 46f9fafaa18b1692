"""Self-learning rounds as a library: pseudo-labelled datasets, evaluation, champion models,
MLflow tracking with explicit run ids. No Prefect here (``selfpose/tasks/`` and ``selfpose/flows/`` wrap it)."""
