"""Factor-graph backend (GTSAM), multi-session maps, evaluation, plots, pipeline and CLI."""
