"""Training-set synthesis: `scenes` (procedural scenes), `defocus` (defocus rendering) and
`datasets` (``hdfd synth``: FlyingThings3D or procedural frames into triplets)."""
