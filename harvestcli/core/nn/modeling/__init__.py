"""The networks, built from parts: `model.py` (LedNet and `ModelConfig`, every checkpoint's config; start here),
`dasnet.py` (DaSNet-v1/v2), `backbone.py`, `neck.py`, `heads.py`, `mask_head.py`, `anchors.py`, `fuse.py`."""
