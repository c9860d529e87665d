"""What a run needs around the training loop: checkpoints, resume, faults and signals, DDP, tracking, progress."""
