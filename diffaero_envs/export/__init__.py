"""ONNX export of policies and observation functions, with a deployment contract."""
