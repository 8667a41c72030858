"""Visual-odometry frontend: sequences in, keyframes and relative motions (a pose graph) out."""
