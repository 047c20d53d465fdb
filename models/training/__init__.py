"""Training: datasets over SemanticKITTI roots (real or PS³ synthetic), augmentation, losses
(LMSCNet multi-scale CE, the S²D² objective of docs/method.md, "Training objective"), EMA, the trainer
(single process or torch DDP through ``torchrun``) and export through :mod:`models.checkpoints`.

Nothing outside ``models.training`` imports it.
"""
