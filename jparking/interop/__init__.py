"""Interop with the PyTorch reference and deployment (docs/interop.md).

- `jparking.interop.convert`: reference checkpoints ↔ jparking runs, EfficientNet ImageNet
  weights into the backbone (`python -m jparking.interop.convert ...`).
- `jparking.interop.export`: the jitted planner as a serialised `jax.export` artefact
  (`python -m jparking.interop.export ...`).
"""
