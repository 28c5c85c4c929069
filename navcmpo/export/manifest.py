"""What an export is and what it is of: its manifest's kind, the extra it needs, the checkpoint's identity.

Shared by the exporter (onnx_export) and the runtime (runtime), so that the runtime, which evaluation loads,
does not import the exporter.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

from navcmpo.errors import NavcmpoError

KIND = "navcmpo.export"
MANIFEST = "export.json"


def require_onnx() -> None:
    """A one-line error naming the install line where the `onnx` extra is missing."""
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as exc:
        raise NavcmpoError(f"ONNX export and --runtime onnx need the onnx extra ({exc.name} is missing): "
                           "pip install 'navcmpo[onnx]'") from None


def weights_sha256(checkpoint) -> str:
    """The checkpoint's identity for an export: sha256 of its model.safetensors."""
    from navcmpo.models.checkpoint import WEIGHTS

    h = hashlib.sha256()
    with open(Path(checkpoint) / WEIGHTS, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
