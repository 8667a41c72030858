"""Pose graphs and their optimisation: the graph record, g2o files, GTSAM conversion, LM/GNC,
iSAM2 and the pairwise-consistency (PCM) filter for wrong loop closures."""
