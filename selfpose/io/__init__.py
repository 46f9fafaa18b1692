"""Input/output: BOP scenes and models, the Parquet artifact store, atomic files."""
