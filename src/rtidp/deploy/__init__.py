"""Deployment: whole predictions as single compiled graphs, their ONNX export and an onnxruntime-only runner."""
