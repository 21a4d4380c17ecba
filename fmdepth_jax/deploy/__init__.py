"""Deployment: exported artefacts (ONNX, jax.export) and prediction on files and videos."""
