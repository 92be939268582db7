"""RS-CL training: loss and soft targets, cutoff augmentations, schedules, feature cache, data,
the trainer loop, checkpoints and distributed (gloo DDP) helpers."""
