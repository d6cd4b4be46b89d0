"""Deployment: whole predictions as single compiled graphs, their ONNX export and an onnxruntime-only runner."""

CONTROLLER_BACKENDS = ("graph", "jit", "jit-opt", "onnx", "eager")
"""How a controller runs (plain data, so the CLI lists them without importing torch). graph: the network traced
(TorchScript) for full denoises and each warm prediction one compiled graph (falling back to the traced network's
Python loop for warm starts a graph does not cover: adaptive, DDIM steps); jit / jit-opt / onnx: the network alone
compiled, the sampling loop in Python; eager: plain PyTorch."""
DEFAULT_BACKEND = "graph"
