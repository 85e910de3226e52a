"""Deployment: the static-shape head as a ``torch.export`` program, an ONNX file or an
AOTInductor package (:mod:`~trnet.deploy.export`)."""

from trnet.deploy.export import (
    DeployableHead,
    MaskDeployableHead,
    OnnxHead,
    compile_program,
    deployable,
    example_inputs,
    export,
    export_onnx,
    export_program,
    graph_inputs,
    load_compiled,
    load_program,
    target_indices,
)

__all__ = ["DeployableHead", "MaskDeployableHead", "OnnxHead", "compile_program", "deployable",
           "example_inputs", "export", "export_onnx", "export_program", "graph_inputs",
           "load_compiled", "load_program", "target_indices"]
