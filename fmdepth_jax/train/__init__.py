"""Training: the state, optimiser and train step, the loop, checkpoints, train.py's job."""
