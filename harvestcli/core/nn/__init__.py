"""The networks and what they need, free of any stage above them (nn never imports train, detect or segment):
`modeling/` (LedNet `model.py`, DaSNet `dasnet.py`, their backbones, necks and heads), `data/` (training samples,
augmentation, letterboxing; merging and splitting datasets), `losses/`, `checkpoint.py` (the weights format and
building a model from it; start here), `inference.py` and `postprocess.py` (boxes from a batch), `release.py`
(measuring and packaging weights), `device.py`, `allocator.py`, `weights_file.py` (safe torch.load checks).
"""
