"""ONNX export of policies and observation functions, with a deployment contract (SPEC.md 10).

The ONNX parts need the ``onnx`` extra (``onnx``, ``onnxruntime``, ``onnxscript``).
"""

from diffaero_envs.export.onnx import (
    ExportError,
    evaluate_onnx,
    export_onnx,
    load_contract,
    observation_inputs,
    onnx_session,
    policy_inputs,
    world_to_action_frame,
)

__all__ = [
    "ExportError",
    "evaluate_onnx",
    "export_onnx",
    "load_contract",
    "onnx_session",
    "observation_inputs",
    "policy_inputs",
    "world_to_action_frame",
]
