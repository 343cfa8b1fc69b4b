"""The pose graph of a flight's keyframes (GTSAM: the only place it is imported)."""
