"""Trained policies as self-describing ONNX files (``coral export``) and
playing them without pickle or torch (``coral eval --onnx``).

* :mod:`coral.export.onnx` writes one graph: the deterministic actor with
  the model's observation normalization baked in and its actions in the
  action box, as stable-baselines3's ``predict(deterministic=True)``
  gives them, mapped to the simulator's (steer, throttle, brake) where the
  policy acts on another space (``coral.action_space``); for a camera baseline the frozen VAE encoder is inside the
  same graph, which then takes the camera frame (class ids) and the
  non-image part of the observation.
* :mod:`coral.export.runtime` loads such a file with onnxruntime (CPU),
  checks its metadata and gives an :class:`~coral.export.runtime.OnnxPolicy`
  that :func:`coral.evaluate.evaluate` plays like a
  :class:`coral.models.LoadedPolicy`.

Both need the ``onnx`` extra (``pip install 'coral[onnx]'``): export uses
``onnx`` (and torch), playback only ``onnxruntime``.
"""

from __future__ import annotations

from typing import Any

#: ``coral.format`` of the files written here.
FORMAT = "coral-onnx-policy/1"
#: Version of the observation layout a file's inputs follow: bump it when
#: the simulator's observation vector or a baseline's non-image part changes
#: meaning. The layout itself is stored too and compared on load.
OBSERVATION_LAYOUT_VERSION = 1
#: Graph input of CORAL (the simulator's vector) and of the baselines'
#: non-image part; the baselines' camera frame; the action output.
OBS_INPUT = "obs"
CAMERA_INPUT = "camera"
ACTION_OUTPUT = "actions"
#: Action names, in output order.
ACTION_NAMES = ("steer", "throttle", "brake")
#: Every metadata key a file holds (values are JSON text).
METADATA_KEYS = (
    "coral.format", "coral.system", "coral.observation_layout_version", "coral.observation_layout",
    "coral.lidar_bins", "coral.env_config", "coral.aux_scales", "coral.camera", "coral.inputs", "coral.outputs",
    "coral.action_box", "coral.action_space", "coral.obs_normalization", "coral.source",
)


def require(module: str) -> Any:
    """Imports ``onnx`` or ``onnxruntime``, or says which extra installs it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"{module} is not installed; ONNX export and playback need the 'onnx' extra: "
                          "pip install 'coral[onnx]'") from None
