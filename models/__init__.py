"""gssc-serve models: SemanticKITTI formats, geometry, metrics, the frozen bases, the S2D2 refiner,
its schedulers, the pipeline, checkpoints, training and PS3 synthesis. Imports numpy/torch, never FastAPI."""
