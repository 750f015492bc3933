"""The project's ONNX networks loaded for the CPU, with errors that say what to do."""

from __future__ import annotations

import os
from typing import Any

from appliance.errors import CourtsideError


class ModelError(CourtsideError):
    """An ONNX model cannot be loaded or does not have the expected shape."""


def load_session(path: str, threads: int, what: str, config_key: str, side: int) -> tuple[Any, str]:
    """An onnxruntime session of the model at `path` (`what`: "ball detector", …; `config_key`: the
    [analysis] key that names another file) taking (N, 3, side, side); returns it and its input's
    name. One intra-op thread pool of `threads`, run sequentially: the decoder and the fits have
    the other cores."""
    import onnxruntime as ort  # heavy: imported only when a network is made

    if not os.path.isfile(path):
        raise ModelError(f"{what} model not found: {path}",
                         hint=f"set [analysis] {config_key} to an .onnx file, or leave it empty for the shipped model "
                              "(make model rebuilds it)")
    so = ort.SessionOptions()
    so.intra_op_num_threads = max(1, int(threads))
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    try:
        session = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own untyped errors
        raise ModelError(f"cannot load {what} model {path}: {exc}", hint="rebuild it with `make model`") from exc
    inp = session.get_inputs()[0]
    if list(inp.shape[1:]) != [3, side, side]:
        raise ModelError(f"model {path} takes {inp.shape}, expected (N, 3, {side}, {side})", hint="rebuild it with `make model`")
    return session, inp.name
