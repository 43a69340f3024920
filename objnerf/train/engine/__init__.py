"""The training engine: the trainer, its optimiser, losses, ray pool and schedules."""
