"""The automatic labeller (the thesis's C-RCNN, SPEC §4 "label").

Stages: features.py (pyramid, colour coherence vector + HOG per pixel) → pixels.py (one Gaussian mixture per
class) → centres.py (patches, circle Hough, anchors, NMS) → refine.py (NCC template matching; its value is the
score) → roi_filter.py (small CNN, torch: drops non-fruit ROIs, regresses boxes). fit.py learns a model from seed boxes; model.py saves and loads it without pickle.

Start at `run.run_label` (what `harvest label` calls), then `pipeline.Labeller` (--method crcnn) or
`model_labeller.ModelLabeller` (--method model, the default: the bundled DaSNet-v2; `fit_model` fine-tunes it on
seed images). `parallel` labels frames on several processes, `review` ranks the images most worth correcting,
`scoring` scores labels against seed boxes.
"""

from harvestcli.core.label.fit import FitConfig, fit, load_seed
from harvestcli.core.label.model import LabellerModel, LabellerParams, default_model_path, load_model, save_model
from harvestcli.core.label.pipeline import STAGES, Label, Labeller

__all__ = ["FitConfig", "Label", "Labeller", "LabellerModel", "LabellerParams", "STAGES", "default_model_path",
           "fit", "load_model", "load_seed", "save_model"]
