"""The run steps behind the commands: `infer`, `evaluate`, `train` (with `patches`, its
training data), `report`, `metrics` and `rectify` (DSLR pairs into triplets)."""
