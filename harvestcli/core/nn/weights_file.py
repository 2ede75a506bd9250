"""Reading a torch weights file safely: `would_run_code` tells a pickle that only the unsafe loader reads (one
that would run code on loading) from a file that is merely not ours. It sits below both the checkpoint format
(`nn.checkpoint`) and the backbones' `--pretrained` loader (`nn.modeling.backbone`), so neither imports the other.
"""

from __future__ import annotations

from pathlib import Path


def would_run_code(path: str | Path, err: BaseException) -> bool:
    """Whether torch's weights-only loader refused `path` (the UnpicklingError `err`) as a pickle: one holding more
    than tensors and plain values, which only the unsafe loader (running its code) reads. It is never loaded so."""
    import pickle
    import zipfile

    if not isinstance(err, pickle.UnpicklingError):
        return False
    try:
        if zipfile.is_zipfile(path):  # torch.save's format: a zip holding data.pkl
            with zipfile.ZipFile(path) as z:
                return any(n.endswith(".pkl") for n in z.namelist())
        with open(path, "rb") as fh:
            return fh.read(1) == b"\x80"  # a raw pickle (protocol 2 and later open with PROTO)
    except OSError:
        return False
