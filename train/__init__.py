"""Training stage: one trainer, the checkpoint wrapper, metric writers, evaluation."""
