"""The backend: pose graphs and their optimisation (`graph`), GPS (`gps`), maps on disk (`maps`)
and trajectory evaluation with its figures (`evaluation`). GTSAM types stay inside it."""
