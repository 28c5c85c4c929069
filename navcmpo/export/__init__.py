"""Deployment: a checkpoint's planner as ONNX graphs (onnx_export) and their planner under ONNX Runtime (runtime).

    navcmpo.export.onnx_export.export_onnx(checkpoint, out, ...) -> manifest
    navcmpo.export.runtime.load_onnx_planner(checkpoint, export_dir) -> OnnxPlanner (NavPolicy.plan's interface)

Needs the `onnx` extra (onnx, onnxscript, onnxruntime): pip install 'navcmpo[onnx]'.
"""
