"""Training: the loop, its options, evaluation."""
