"""ONNX export of policies and observation functions, with a deployment contract (SPEC.md 10).

Every loader (:func:`load_contract`, :func:`onnx_session`, :func:`evaluate_onnx`,
:func:`read_scene_sdf`) raises :class:`ExportFormatError` (a ``ValueError``) naming the file
and what is wrong with it. The ONNX parts need the ``onnx`` extra (``onnx``, ``onnxruntime``,
``onnxscript``).
"""

from diffaero_envs.export.errors import ExportError, ExportFormatError
from diffaero_envs.export.onnx import (
    evaluate_onnx,
    export_onnx,
    load_contract,
    observation_inputs,
    onnx_session,
    policy_inputs,
    world_to_action_frame,
)
from diffaero_envs.export.sdf import export_scene_sdf, read_scene_sdf

__all__ = [
    "ExportError",
    "ExportFormatError",
    "evaluate_onnx",
    "export_onnx",
    "export_scene_sdf",
    "load_contract",
    "onnx_session",
    "observation_inputs",
    "policy_inputs",
    "read_scene_sdf",
    "world_to_action_frame",
]
