"""Training (Lightning) and evaluation (torch.distributed), two-stage: teacher, then students."""
