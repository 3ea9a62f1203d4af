"""The run steps behind the commands: `infer`, `evaluate`, `train` (with `patches`, its
training data, and `camera_effects`, their real-camera augmentations), `report`, `metrics`
and `rectify` (DSLR pairs into triplets)."""
